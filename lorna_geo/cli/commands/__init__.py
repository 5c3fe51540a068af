"""One module per subcommand; discovered by :func:`lorna_geo.cli.main.build_parser`."""
