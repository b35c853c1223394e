"""``afp annotate``: a local browser tool that turns point prompts on key frames into continuous masks.

Rooms (one job each): :mod:`.sources` reads frames (folder, video, LeRobot episode+camera),
:mod:`.segment` turns points into a key-frame alpha, :mod:`.propagate` carries key-frame alphas
through the episode, :mod:`.session` holds the editable state (layers, points, undo, autosave),
:mod:`.export` writes the paper's data layout and mask stores, :mod:`.server` is the local JSON API
and page. Nothing here imports torch models or transformers at import time.
"""
