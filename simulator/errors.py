"""Errors for bad input. Their message is one line that names the file or value and the problem;
the command-line tools print it as is and exit non-zero."""


class RimrError(ValueError):
    """Bad user input: a mesh, config, shard folder, checkpoint or capture that cannot be used."""
