"""pi05 adapter: adapter.py (the PolicyAdapter), tiny.py (the offline tiny build)."""
