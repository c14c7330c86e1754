"""``python -m probeflow_eval.cli`` is ``python -m probeflow_eval``: the entry point, quiet before the imports."""

import runpy

runpy.run_module("probeflow_eval", run_name="__main__", alter_sys=True)
