"""The whole protocol as stages, below pipeline.py and replicates.py: pipeline_plan.py (the flags, the stages and
their files, before anything runs), pipeline_commands.py (each stage's command line), pipeline_jobs.py and
stage_jobs.py (stages as submitit or SLURM jobs), pipeline_summary.py (how a pipeline ends), sweep.py (several
pipelines: games or base-seed replicates), preregistration.py (a pre-registered sweep's plan) and
select_checkpoint.py (a stage script: the base checkpoint chosen by independent games). It runs the entry scripts
ppo_pnn_memento.py and evaluate_memento_buffer.py as subprocesses and reads their Args; they never import it.
"""
