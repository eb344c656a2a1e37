"""Research code: acting rules and scripts under measurement, not part of the sb3-anq package.

An option here is judged by the rule written for it in docs/research/learning-redesign.md before
its first result; one that wins moves into ``sb3_anq`` as a public argument, one that loses is
removed and its measured rows stay in docs/results.md.
"""
