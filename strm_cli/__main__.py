"""`python -m strm_cli ...` is the `strm` command."""

import sys

from strm_cli.main import main

sys.exit(main())
