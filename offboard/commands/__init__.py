"""One module per ``offboard`` subcommand (sim, fly, check, export, plot, tune, params, relay,
compare, report, identify, campaign): each has ``register(subparsers)`` and a thin ``run`` that
parses, calls the libraries and prints. Commands import libraries; no library imports a command
(tests/test_architecture.py). A module is imported only when its subcommand runs (offboard.cli).
"""
