"""Tiny, randomly initialised, structurally faithful builds of policies that have no PyPI package.

They exist so the adapters' tests run the real adapter code on CPU in seconds. Heavy imports stay inside
each module; importing this package imports nothing.
"""
