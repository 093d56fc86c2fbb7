"""The game backends behind memento_env.py's contract: vectorised envs that step, snapshot and restore emulator
states for the Memento reset. atari_env.py (ALE via ale-py, the thesis's Atari preprocessing, worker processes),
minatar_env.py (MinAtar in-process, its states as numpy) and gym_env.py (1-D gymnasium ids such as CartPole, no
restore); game_backends.py picks one by env id. Used by the trainer, the evaluator and evaluation/; they import only
memento_env.py.
"""
