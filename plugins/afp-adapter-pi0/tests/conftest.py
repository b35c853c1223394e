"""Runs afp's adapter contract suite (``afp.testing``) on this plugin's ``pi0`` adapter beside its own tests.

Deliberately unguarded: without ``afp.testing`` the plugin import fails and so does the run, because a
plugin tested without the contract suite is not tested. ``pytest plugins/afp-adapter-pi0/tests`` runs both;
the same suite on any installed adapter is ``pytest -p afp.testing --afp-adapter NAME``.
"""

pytest_plugins = ["afp.testing"]

#: The adapters afp.testing checks in this session (read from loaded conftests).
AFP_ADAPTERS = ["pi0"]
