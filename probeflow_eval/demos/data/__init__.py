"""Demonstration datasets: one ``.npz`` file per task plus a ``meta.json``, written by ``probeflow-eval collect``.

On-disk layout of a dataset directory::

    meta.json              {"format": "probeflow-demos/1", "suite": ..., "tasks": [...], "state_dim": S,
                            "action_dim": A, "multimodality": {...}, "command": ..., "created": ...}
                           written last: a directory holding it is a complete dataset
    collect.json           written first by ``collect``: its config and each finished task's sha256, so an
                           interrupted collection resumes (``probeflow_eval.demos.collect``)
    <task>.npz             state        float32 [T, S]   observation["state"] at every step
                           action       float32 [T, A]   the expert's action at that step (already clipped)
                           episode_ends int64   [E]      exclusive end index of each episode in the T rows
                           success      bool    [E]      did the expert succeed in that episode
                           mode         int64   [E]      which expert strategy (multimodality) the episode used
                           seed         int64   [E]      the env seed of the episode

Every episode is kept, successful or not (``success`` says which); training filters.
"""

from probeflow_eval.demos.data._format import DemoDataset, TaskDemos, load_dataset, write_meta, write_task_demos

__all__ = ["DemoDataset", "TaskDemos", "load_dataset", "write_meta", "write_task_demos"]
