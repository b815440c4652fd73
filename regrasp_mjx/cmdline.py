"""The error contract of every command: bad input is one ``error: ...`` line and exit status 2.

argparse's own errors (an unknown flag, an invalid choice, a missing argument) print a usage
block first, which for ``train.py`` runs to a hundred lines; ``Parser`` prints only the error
line, as the commands do for the errors they find themselves. Standard library only, so the
deployment package uses it too.
"""

from __future__ import annotations

import argparse
import sys


class Parser(argparse.ArgumentParser):
  """argparse with its usage errors as one ``error: ...`` line on stderr and exit status 2."""

  def error(self, message: str):
    print(f"error: {' '.join(message.split())}", file=sys.stderr)
    sys.exit(2)
