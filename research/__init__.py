"""Research code: acting rules, scripts and tables of options under measurement, not part of the sb3-anq package.

An option here is judged by the rule written for it in docs/research/learning-redesign.md before
its first result (``research/options_table.py`` applies the rules to the runs in ``research/results/``);
one that wins moves into ``sb3_anq`` as a public argument, one that loses is removed and its measured
rows stay in docs/results.md. Its tests are outside the default suite: ``pytest research/tests``.
"""
