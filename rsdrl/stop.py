"""The stop request of a run: ``StopFlag``, SIGINT / SIGTERM seen by a watchdog thread."""

from __future__ import annotations

import os
import signal
import threading

import jax
import numpy as np


class StopFlag:
  """The first SIGINT/SIGTERM asks the loop to save and stop after the current chunk; a second
  one ends the process at once, with exit status 128 + the signal and nothing saved since the
  last checkpoint.

  Python runs a signal's handler only between bytecodes of the main thread, so while that thread
  is inside XLA (the first chunk's compile: minutes for images on a CPU) neither signal would be
  seen, and two signals that arrive then count as one. A watchdog thread reads the signals
  from ``signal.set_wakeup_fd``, which the interpreter writes at delivery: it says at once that
  the stop is pending, and on the second signal it ends the process itself."""

  def __init__(self):
    self.signum = None
    self._old = {}
    self._wakeup = None  # (the pipe's write end, the previous wakeup fd) while watching

  def __enter__(self):
    for sig in (signal.SIGINT, signal.SIGTERM):
      try:
        self._old[sig] = signal.signal(sig, self._handle)
      except ValueError:  # not the main thread: no handlers, no watchdog
        return self
    read, write = os.pipe()
    os.set_blocking(write, False)
    previous = signal.set_wakeup_fd(write, warn_on_full_buffer=False)
    self._wakeup = (write, previous)
    threading.Thread(target=self._watch, args=(read,), daemon=True, name="rsdrl-stop").start()
    return self

  def _handle(self, signum, frame):
    if self.signum is None:  # the second one is the watchdog's
      self.signum = signum

  @staticmethod
  def _watch(read: int) -> None:
    seen = 0
    while data := os.read(read, 64):  # b"" once __exit__ closes the write end
      for signum in data:
        if signum not in (signal.SIGINT, signal.SIGTERM):
          continue
        name = signal.Signals(signum).name
        seen += 1
        if seen == 1:
          os.write(2, f"\n{name}: stopping after the current chunk (again: at once)\n".encode())
        else:
          os.write(2, f"\n{name} again: stopped at once, nothing saved\n".encode())
          os._exit(128 + signum)
    os.close(read)

  def agreed(self):
    """The stop request of any process (all processes must stop at the same chunk, since a
    checkpoint is a collective); the local one when there is a single process."""
    if jax.process_count() == 1:
      return self.signum
    from jax.experimental import multihost_utils

    seen = multihost_utils.process_allgather(np.int32(self.signum or 0))
    self.signum = int(np.max(seen)) or None
    return self.signum

  def __exit__(self, *exc):
    if self._wakeup is not None:
      write, previous = self._wakeup
      signal.set_wakeup_fd(previous)
      os.close(write)  # the watchdog reads b"", closes its end and ends
      self._wakeup = None
    for sig, old in self._old.items():
      signal.signal(sig, old)
