"""The ``focusd`` verbs, one module each (``HELP``, ``add_arguments(parser)``, ``run(args)``),
dispatched by :mod:`focusd.daemon.cli`; ``stack_args`` holds the stack options they share and
``progress`` the terminal progress display."""
