"""One module per ``ngif`` verb; each has ``add_parser(subparsers)`` and sets ``func`` on its parser."""
