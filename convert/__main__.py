"""python -m convert SRC DST [--arch ARCH] [--verify], from a clone: pcjax.convert's command line (pcjax-convert)."""

import sys

from pcjax.convert.__main__ import main

if __name__ == "__main__":
    sys.exit(main())
