"""The ``afp`` command line (typer). Sub-apps live one per module and import heavy code lazily."""
