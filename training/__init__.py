"""What ppo_pnn_memento.py needs besides its PPO loop: run_bookkeeping.py (the stage's mode, resume and its checks,
checkpoints, metrics records, wandb), plateau.py (the plateau rule of Sec. 3.3.1, also replayed by the reports) and
ranks.py (the torchrun seam: one process without it). Used by the trainer, and plateau.py by reports and tests; they
import pnn.py and memento_env.py, never the trainer.
"""
