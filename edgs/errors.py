"""Errors that the command line reports as one clear message and a non-zero exit."""


class EdgsError(Exception):
    """A problem with the user's input or environment. The message names the file and the problem."""


class SceneError(EdgsError, ValueError):
    """Bad scene input (missing files, corrupt images, inconsistent poses...)."""
