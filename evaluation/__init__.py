"""Playing whole games with trained agents, below evaluate_memento_buffer.py and analyze.py: column_selector.py (which
column acts in a K-column agent: the score switch and the learned selector, also a stage script the pipeline runs),
buffer_summary.py (the summary.json beside each buffer), videos.py (mp4s of play), analysis_games.py and
transfer_analysis.py (analyze.py's two studies, Sec. 4.2.3 and 5.2). They import pnn.py, memento_env.py and games/.
"""
