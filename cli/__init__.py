"""The command line of the entry scripts. sections.py turns a script's flat Args dataclass into the --help groups tyro
shows (one section per concern, a line for what an unset flag does, --x/--no-x pairs) and back into flat fields. Used
by ppo_pnn_memento.py, evaluate_memento_buffer.py, analyze.py and pipeline.py (through protocol/pipeline_plan.py);
it imports nothing of the project.
"""
