"""What an episode's exception means: the policy's failure, a cancelled episode, or an error of the machine.

An evaluation counts only outcomes of the policy. The rule, in one place:

- :class:`PolicyFailure` (non-finite actions from the velocity field, a simulator driven to a non-finite
  state): the policy did it, and the same policy, scene and noise would do it again, so the episode is a
  **failure**, counted in every rate, with the reason in its record's ``failure`` field.
- :class:`Cancelled`: the run is stopping (Ctrl-C, SIGTERM); the episode is dropped, not recorded.
- Any other exception (the simulator or renderer cannot start, a worker died, an ``OSError`` such as a full
  disk, out of memory, a bug in an adapter) is an **error**: never a success or a failure. It is recorded in
  the record's ``error`` field, left out of every rate, counted in tables, retried on resume, and makes the
  run exit 1.
"""

from __future__ import annotations


class PolicyFailure(Exception):
    """The policy's own failure: counted as a failed episode, with this message as the reason."""


class SimulationDiverged(PolicyFailure, FloatingPointError):
    """The simulator reached a non-finite state under the policy's (finite, clipped) actions."""


class Cancelled(Exception):
    """The run is stopping: the episode or solve in flight is abandoned and not recorded."""
