"""One module per ``jaxmdrl`` subcommand (discovered by :mod:`jaxmdrl.cli`)."""
