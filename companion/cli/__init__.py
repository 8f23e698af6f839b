"""The ``companion`` command line: argument parsing and one handler per subcommand.

Only what a command needs is imported when it runs, so ``companion --help`` stays fast.
"""
