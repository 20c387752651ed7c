"""bpe-mav: bearing-only formation control of drone swarms over MAVLink.

Layers (each knows only those below it):

- ``bpe_mav.formation``: the paper's mathematics in numpy, no I/O.
- ``bpe_mav.config``: scenario files (TOML) to validated dataclasses.
- ``bpe_mav.cli``: the ``bpe-mav`` command line.
"""

__version__ = "0.1.0"
