"""Runs afp's adapter contract suite (``afp.testing``) on this plugin's ``pi0`` adapter beside its own tests.

Deliberately unguarded: without ``afp.testing`` this import fails and so does the run, because a plugin
tested without the contract suite is not tested. The documented command (README) is
``pytest -p afp.testing --afp-adapter pi0 plugins/afp-adapter-pi0/tests``.
"""

pytest_plugins = ["afp.testing"]
