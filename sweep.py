"""Run a list of variants x seeds, resumable (mjx_kandreamer/sweep.py; `python sweep.py --help`)."""

import sys

from mjx_kandreamer import sweep

if __name__ == '__main__':
  sys.exit(sweep.main())
