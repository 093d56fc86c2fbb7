"""The numbers and tables the reports print: stats.py (mean, IQM, bootstrap CIs, the paired sign-flip test over
bases, Holm; rliable's definitions in numpy) and whole_games_report.py (whole_games.md/.png from whole_games.json).
Used by report.py, replicates.py and protocol/select_checkpoint.py; they import only memento_env.py.
"""
