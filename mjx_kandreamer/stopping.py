"""Stopping a run on SIGINT / SIGTERM without losing a checkpoint or a log line.

The first signal asks the run to stop after the jitted call in flight (the driver checks
`Stop.signum` between calls, saves a checkpoint and exits 130 / 143); a second one quits at
once, keeping the last checkpoint. While the driver waits on work in a background thread
(initialising, compiling) it polls with `Stop.wait`, so that a signal is heard there too.
"""

from __future__ import annotations

import concurrent.futures
import os
import signal
import sys

PROGRAM = 'train.py'          # the name the one-line messages start with


class Stop:
  """Installs the SIGINT / SIGTERM handlers until `restore`; `signum` is the first signal."""

  def __init__(self):
    self.signum = None
    self.waiting = False            # in `wait`, which reports the stop itself
    self._old = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}

  @property
  def status(self) -> int:
    """The exit status of a stopped run: 130 after SIGINT, 143 after SIGTERM."""
    return 130 if self.signum == signal.SIGINT else 143

  def _on_signal(self, signum, frame):
    del frame
    if self.signum is not None:
      quit_now(self.status, f'signal {signum} again: quitting now; the last checkpoint is kept')
    self.signum = signum
    if not self.waiting:
      print(f'\n{PROGRAM}: signal {signum}: stopping after the current call (again to quit at '
            'once)', file=sys.stderr, flush=True)

  def wait(self, future, what: str, on_stop):
    """future.result(), checking for a signal every 0.1 s; on one, `on_stop(what)` (which
    quits)."""
    self.waiting = True
    try:
      while True:
        if self.signum is not None:
          on_stop(what)
        try:
          return future.result(timeout=0.1)
        except concurrent.futures.TimeoutError:
          pass
    finally:
      self.waiting = False

  def restore(self):
    for s, handler in self._old.items():
      signal.signal(s, handler)


def exit_process(status: int, stop: Stop):
  """Ends the process with `status`. After a signal it skips the interpreter's teardown
  (`quit_now`'s exit): the teardown puts SIGINT / SIGTERM back to their default action, so a
  second signal there would kill the process and lose its exit status, and once the stopped
  run has returned, its logs and checkpoints are closed."""
  if stop.signum is None:
    sys.exit(status)
  _exit_now(status)


def quit_now(status: int, message: str):
  """Ends the process at once with `status` after one line on stderr: no interpreter teardown,
  which would wait for (or crash in) a compilation still running in a background thread."""
  print(f'\n{PROGRAM}: {message}', file=sys.stderr)
  _exit_now(status)


def _exit_now(status: int):
  """os._exit(status) once stdout and stderr are flushed."""
  sys.stdout.flush()
  sys.stderr.flush()
  os._exit(status)
