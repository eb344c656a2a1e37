"""
ANQ's acting rules: how the policy forms an action from the memory's rows, and the evidence it used.

The policy holds one :class:`ActingRule`. :class:`BestQ` is the paper's (eq. 8-9: the stored action
of the neighbour with the highest q); :class:`EliteRule` (not in the paper) acts from the best stored
episodes, and takes the paper's rule in the exploring episodes that do not follow them;
:class:`EliteARS` adds to the elite's regression a linear correction of the state that Augmented Random
Search improves from the exploring episodes' returns. Each
decision carries its evidence and how it formed the action (:class:`Decision`), so an explanation is
built from the very call that acts; the rule words it (:meth:`ActingRule.describe`). A new rule subclasses :class:`ActingRule` and is passed as
``policy_kwargs=dict(acting_rule=MyRule, acting_rule_kwargs=...)``.
"""

import importlib

from sb3_anq.anq.acting.base import ActingRule, Decision, Embed, RuleDescription, uniform_actions
from sb3_anq.anq.acting.best_q import BestQ
from sb3_anq.anq.acting.elite import EliteEpisodes, EliteRule
from sb3_anq.anq.acting.elite_ars import EliteARS

__all__ = ["ACTING_RULES", "ActingRule", "BestQ", "Decision", "EliteARS", "EliteEpisodes", "EliteRule", "Embed",
           "RuleDescription", "rule_class", "uniform_actions"]

#: The rules by the names ``policy_kwargs=dict(acting_rule=...)`` takes (a class works as well).
ACTING_RULES: dict[str, type[ActingRule]] = {"best_q": BestQ, "elite": EliteRule, "elite_ars": EliteARS}


def rule_class(acting_rule: str | type[ActingRule]) -> type[ActingRule]:
    """
    The class of ``acting_rule``: a name of :data:`ACTING_RULES`, an :class:`ActingRule` subclass, or
    its import path ``"package.module.Class"`` (how a zoo entry's ``policy_kwargs`` string names a rule
    of its own, as the zoo's ``env_wrapper`` names a wrapper).
    """
    if isinstance(acting_rule, str) and acting_rule not in ACTING_RULES and "." in acting_rule:
        module_name, _, class_name = acting_rule.rpartition(".")
        try:
            acting_rule = getattr(importlib.import_module(module_name), class_name)
        except (ImportError, AttributeError) as error:
            raise ValueError(f"acting_rule {acting_rule!r}: cannot import it ({error}).") from None
    if isinstance(acting_rule, str):
        if acting_rule not in ACTING_RULES:
            raise ValueError(f"acting_rule must be one of {sorted(ACTING_RULES)} or an ActingRule subclass, got {acting_rule!r}.")
        return ACTING_RULES[acting_rule]
    if not (isinstance(acting_rule, type) and issubclass(acting_rule, ActingRule)):
        raise ValueError(f"acting_rule must be one of {sorted(ACTING_RULES)} or an ActingRule subclass, got {acting_rule!r}.")
    return acting_rule
