"""The run layer: seeded multi-episode, multi-seed evaluation of one policy under several solvers.

>>> import tempfile
>>> from probeflow_eval.run import RunConfig, evaluate
>>> config = RunConfig.resolve(suite="metaworld_mt50", policy="metaworld_wall_multimodal", tasks="reach-wall-v3",
...                            solvers=["euler:n=10", "probeflow"], episodes=1, seeds="0", max_steps=16)
>>> summaries = evaluate(config, tempfile.mkdtemp(), workers=1, progress=False)   # workers=2: two processes
>>> [(s.label, s.episodes, s.nfe) for s in summaries]   # NFE per chunk: ProbeFlow took 2 and 5
[('euler:n=10', 1, 10.0), ('probeflow', 1, 3.5)]

Modules, one concern each: ``config`` (what a run is, checked once), ``episode`` (one episode, no I/O),
``rundir`` (the on-disk format, the lock, resume), ``worker`` (units and the worker process), ``backends``
(serial, process pool, Ray), ``interrupt`` (Ctrl-C / SIGTERM), ``runner`` (``evaluate``). The per-episode record
it writes, ``EpisodeRecord``, lives below the run layer (``probeflow_eval.results.records``) so that aggregation and
reports reach it without importing the run; it is handed on here for users.
"""

from probeflow_eval.results.records import EpisodeRecord
from probeflow_eval.run.backends import BACKENDS, make_backend
from probeflow_eval.run.config import DEFAULT_SOLVERS, RunConfig, SolverChoice
from probeflow_eval.run.episode import EpisodeCancelled, episode_seed, run_episode
from probeflow_eval.run.interrupt import RunInterrupted
from probeflow_eval.run.rundir import RunDir, RunDirInUse, read_run
from probeflow_eval.run.runner import PreflightError, RunErrors, evaluate, preflight

__all__ = [
    "BACKENDS",
    "DEFAULT_SOLVERS",
    "EpisodeCancelled",
    "EpisodeRecord",
    "RunConfig",
    "RunDir",
    "RunDirInUse",
    "PreflightError",
    "RunErrors",
    "RunInterrupted",
    "SolverChoice",
    "episode_seed",
    "evaluate",
    "make_backend",
    "preflight",
    "read_run",
    "run_episode",
]
