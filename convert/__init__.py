"""`import convert` from a clone: the torch checkpoint converter, which installs as pcjax.convert.

The repository keeps this folder at its top so that `python -m convert` works from a clone; it is not installed
(a top-level package named `convert` could clash with another distribution's). Installed, the command is
`pcjax-convert` and the library `pcjax.convert`.
"""

from pcjax.convert import *  # noqa: F403
from pcjax.convert import __all__  # noqa: F401
