"""Figures and tables of training runs (mjx_kandreamer/report.py; `python report.py --help`)."""

import sys

from mjx_kandreamer import report

if __name__ == '__main__':
  sys.exit(report.main())
