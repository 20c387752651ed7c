"""Exceptions raised by bpe-mav.

Every error a user can cause derives from :class:`BpeMavError` and also from the
matching built-in, so callers may catch either. Messages name the offending value
and where it came from; the command line prints them as one line.
"""


class BpeMavError(Exception):
    """Base of every error bpe-mav raises on purpose."""


class ConfigError(BpeMavError, ValueError):
    """A scenario or command-line value is invalid (names the file and key)."""


class GeometryError(BpeMavError, ValueError):
    """A configuration is degenerate: e.g. two agents of an edge coincide."""
