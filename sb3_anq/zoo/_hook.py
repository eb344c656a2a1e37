"""
Start-up hook that registers ANQ with the RL Zoo (standard library only, never imports torch).

The RL Zoo has no plugin mechanism: ``--algo`` choices are read from ``rl_zoo3.utils.ALGOS`` when
the argument parser is built. The install puts a copy of this file in site-packages as
``_sb3_anq_zoo_hook.py``, next to ``sb3_anq_zoo.pth``, whose one line calls :func:`install` at
interpreter start. :func:`install` only adds a finder to ``sys.meta_path``; that finder ignores
every import except three modules of the zoo, and when one of those has finished loading it calls
:func:`sb3_anq.zoo.registration.on_zoo_module`, which fills ``ALGOS``, ``HYPERPARAMS_SAMPLER``,
``HYPERPARAMS_CONVERTER`` and the default hyperparameter file. Programs that never import the zoo
pay for one set lookup per import. Any failure here is swallowed or turned into a warning, so a
broken install cannot break an unrelated Python program.
"""

import sys

#: Zoo modules after whose loading ANQ registers itself.
TARGETS = frozenset({"rl_zoo3.utils", "rl_zoo3.hyperparams_opt", "rl_zoo3.exp_manager"})


class ZooModuleFinder:
    """A meta path finder that wraps the loader of the :data:`TARGETS` modules, nothing else."""

    sb3_anq_zoo_hook = True  # marks our finder, so that install() is idempotent

    def find_spec(self, fullname, path=None, target=None):
        if fullname not in TARGETS:
            return None
        for finder in sys.meta_path:
            if getattr(finder, "sb3_anq_zoo_hook", False):
                continue
            find_spec = getattr(finder, "find_spec", None)
            if find_spec is None:
                continue
            spec = find_spec(fullname, path, target)
            if spec is not None:
                break
        else:
            return None
        if spec.loader is not None and hasattr(spec.loader, "exec_module"):
            spec.loader = RegisteringLoader(spec.loader)
        return spec


class RegisteringLoader:
    """Runs the real loader, then registers ANQ in the freshly loaded module."""

    def __init__(self, loader):
        self.loader = loader

    def create_module(self, spec):
        create_module = getattr(self.loader, "create_module", None)
        return create_module(spec) if create_module is not None else None

    def exec_module(self, module):
        # The module sees its real loader (inspect, importlib.resources and reload use it).
        module.__loader__ = self.loader
        if getattr(module, "__spec__", None) is not None:
            module.__spec__.loader = self.loader
        self.loader.exec_module(module)
        register(module)

    def __getattr__(self, name):
        return getattr(self.loader, name)


def register(module):
    """Register ANQ in one loaded zoo module; a failure becomes a warning, never an error."""
    try:
        from sb3_anq.zoo.registration import on_zoo_module

        on_zoo_module(module)
    except Exception as error:  # noqa: BLE001 - the zoo must keep working for its own algorithms
        import warnings

        warnings.warn(
            f"sb3-anq could not register ANQ with the RL Zoo in {module.__name__} "
            f"({type(error).__name__}: {error}); `--algo anq` is not available. "
            "Reinstalling sb3-anq (pip install sb3-anq[zoo]) usually fixes this.",
            RuntimeWarning,
            stacklevel=2,
        )


def install():
    """Put the finder first on ``sys.meta_path`` (once); register at once in zoo modules already loaded."""
    if not any(getattr(finder, "sb3_anq_zoo_hook", False) for finder in sys.meta_path):
        sys.meta_path.insert(0, ZooModuleFinder())
    for name in sorted(TARGETS):
        module = sys.modules.get(name)
        if module is not None:
            register(module)
