"""skynav: a brain-inspired rover navigation daemon with an absolute heading from the polarized sky.

Kept import-light on purpose: drivers and the core import their own modules only.
"""

__version__ = "0.3.0"
