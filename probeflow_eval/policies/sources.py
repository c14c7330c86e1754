"""Where a policy comes from: this project's checkpoints, or another library's, behind one spelling.

A policy spec is ``SOURCE:REF`` for a registered source other than the default (``lerobot:lerobot/smolvla_libero``),
or a bare checkpoint directory / bundled policy name (this project's own format). Two calls serve the run
layer: :func:`describe_policy` (cheap: what the policy was trained on and needs, checked before a run
starts) and :func:`load_policy` (a :class:`FlowPolicy` with a swappable solver, in the worker).

A new source is a :class:`PolicySource` instance registered with ``POLICY_SOURCES.register("name")(source)``.
"""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path
from typing import Any, Protocol

from probeflow_eval.core.registry import Registry


@dataclasses.dataclass(frozen=True)
class PolicyInfo:
    """What the run layer checks a policy against before anything runs."""

    tasks: tuple[str, ...]  #: the tasks it was trained on, in task-index order; () = any task
    horizon: int  #: actions per predicted chunk
    n_action_steps: int  #: actions executed per chunk by default
    suite: str | None = None  #: the env suite it was trained on, when known
    #: ``make_env`` options the policy needs per suite (cameras to render, image sizes); {} = state only
    env_options: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict)
    #: suite -> why the policy cannot be fed that suite's observations (a missing camera, another state size)
    unfit: dict[str, str] = dataclasses.field(default_factory=dict)
    #: the policy resizes images itself (LeRobot's pre-processors), so a protocol may render any size
    any_image_size: bool = False
    #: the solver the checkpoint was saved to decode with (a LeRobot config's ``num_steps``), when it says one
    native_solver: str | None = None

    def env_options_for(self, suite: str) -> dict[str, Any]:
        """The options to build ``suite``'s envs with; a ValueError saying why for a suite it cannot be fed."""
        if suite in self.unfit:
            raise ValueError(self.unfit[suite])
        return dict(self.env_options.get(suite, {}))


class PolicySource(Protocol):
    def describe(self, ref: str) -> PolicyInfo: ...

    def files(self, ref: str) -> tuple[Path, list[Path]] | None:
        """The folder the policy loads from and the files that decide what it computes (weights, configs,
        processors), for :func:`pin_policy`; None when they cannot be located (a hub id not on this disk)."""

    def load(
        self,
        ref: str,
        *,
        solver: Any,
        device: str,
        n_action_steps: int | None,
        suite: str | None = None,
        rename_map: dict[str, str] | None = None,
    ) -> Any:
        """``suite``: the suite it will be fed (a source whose observation mapping is per suite needs it);
        ``rename_map``: replaces a LeRobot checkpoint's saved observation rename map (None keeps it)."""


POLICY_SOURCES: Registry[PolicySource] = Registry("policy source")
NATIVE = "checkpoint"


def split_spec(spec: str | Path) -> tuple[str, str]:
    """``"lerobot:PATH"`` -> ``("lerobot", "PATH")``; anything else is this project's checkpoint format."""
    text = str(spec)
    source, sep, ref = text.partition(":")
    if sep and source in POLICY_SOURCES and source != NATIVE:
        if not ref.strip():
            raise ValueError(f"policy spec {text!r} names the {source!r} source but no checkpoint after the ':'")
        return source, ref
    return NATIVE, text


def describe_policy(spec: str | Path) -> PolicyInfo:
    source, ref = split_spec(spec)
    return POLICY_SOURCES.get(source).describe(ref)


def load_policy(
    spec: str | Path,
    solver: Any = "euler:n=10",
    device: str = "cpu",
    *,
    n_action_steps: int | None = None,
    suite: str | None = None,
    rename_map: dict[str, str] | None = None,
) -> Any:
    """A :class:`~probeflow_eval.policies.FlowPolicy` for any policy spec; ``suite``: the suite it will be fed;
    ``rename_map``: replaces a LeRobot checkpoint's saved rename map, as lerobot-eval's ``--rename_map`` does."""
    source, ref = split_spec(spec)
    return POLICY_SOURCES.get(source).load(
        ref, solver=solver, device=device, n_action_steps=n_action_steps, suite=suite, rename_map=rename_map
    )


def pin_policy(spec: str | Path) -> dict[str, Any]:
    """What a run is pinned to: ``{"spec", "location", "sha256"}``.

    ``location`` is the policy spec with its folder made absolute (what fidelity, calibration and resumes
    load, from any working directory); ``sha256`` hashes the names and bytes of the files that decide what the
    policy computes, so a checkpoint retrained in place is told apart. Both are None where the files cannot
    be located.
    """
    source, ref = split_spec(spec)
    found = POLICY_SOURCES.get(source).files(ref)
    if found is None:
        return {"spec": str(spec), "location": None, "sha256": None}
    folder, files = found
    digest = hashlib.sha256()
    for path in sorted(files):
        digest.update(f"{path.relative_to(folder)}\0{path.stat().st_size}\0".encode())
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                digest.update(block)
    location = str(folder.resolve()) if source == NATIVE else f"{source}:{folder.resolve()}"
    return {"spec": str(spec), "location": location, "sha256": digest.hexdigest()}


def check_pin(pin: dict[str, Any], now: dict[str, Any] | None = None, *, what: str = "this run") -> str:
    """The spec to load for a stored pin; ValueError when the checkpoint it names has changed or gone.

    ``now``: the pin of the policy a resuming command names (refused when it is another checkpoint).
    """
    if not isinstance(pin, dict) or not isinstance(pin.get("spec"), str):
        raise ValueError(f"{what}: the manifest's policy_pin is not an object with a spec, got {pin!r}")
    if pin.get("location") is None:
        return pin["spec"]
    try:
        current = pin_policy(pin["location"])
    except (FileNotFoundError, ValueError) as err:
        moved = _bundled_now(pin)
        if moved is None:
            raise ValueError(
                f"{what} was made with the checkpoint at {pin['location']}, which cannot be read now "
                f"({' '.join(str(err).split())})"
            ) from None
        pin, current = {**pin, "location": moved["location"]}, moved
    if current["sha256"] != pin["sha256"]:
        raise ValueError(
            f"the checkpoint at {pin['location']} changed since {what} was made (sha256 "
            f"{pin['sha256'][:12]} then, {current['sha256'][:12]} now); its results would mix two "
            "policies: restore it, or run into another --out"
        )
    if now is not None and now.get("location") != pin["location"]:
        raise ValueError(
            f"{what} was made with the checkpoint at {pin['location']}, but --policy {now['spec']} "
            f"is {now.get('location')}; run into another --out"
        )
    return pin["location"]


def _bundled_now(pin: dict[str, Any]) -> dict[str, Any] | None:
    """The pin of the bundled policy a stored pin named, where it is installed now, or None.

    A run of a bundled policy stores the folder it was loaded from, which is another path on every machine and
    in every install (a checkout, a wheel); the bundled name and the weights' hash are what identify it, so the
    hash check still refuses a bundled policy that changed."""
    from probeflow_eval.policies.checkpoint import bundled_policies

    source, ref = split_spec(pin["spec"])
    if source != NATIVE or ref not in bundled_policies():
        return None
    return pin_policy(ref)


class CheckpointSource:
    """This project's checkpoints: a directory with config.json + model.safetensors, or a bundled name."""

    def files(self, ref: str) -> tuple[Path, list[Path]]:
        from probeflow_eval.policies.checkpoint import CONFIG, WEIGHTS, resolve_checkpoint

        folder = resolve_checkpoint(ref)
        return folder, [folder / CONFIG, folder / WEIGHTS]

    def describe(self, ref: str) -> PolicyInfo:
        from probeflow_eval.policies.checkpoint import read_policy_config

        config = read_policy_config(ref)
        return PolicyInfo(
            tasks=tuple(config.tasks),
            horizon=config.model.head.horizon,
            n_action_steps=config.n_action_steps,
            suite=(config.dataset or {}).get("suite"),
        )

    def load(
        self,
        ref: str,
        *,
        solver: Any,
        device: str,
        n_action_steps: int | None,
        suite: str | None = None,
        rename_map: dict[str, str] | None = None,
    ) -> Any:
        from probeflow_eval.policies.checkpoint import load_checkpoint_policy

        if rename_map:
            raise ValueError(f"{ref} is a probeflow-eval checkpoint: it has no observation rename map to replace")
        return load_checkpoint_policy(ref, solver=solver, device=device, n_action_steps=n_action_steps)


POLICY_SOURCES.register(NATIVE)(CheckpointSource())


class LazySource:
    """A source whose module is imported when a policy of it is first described or loaded."""

    def __init__(self, module: str, name: str) -> None:
        self.module, self.name = module, name

    def _source(self) -> PolicySource:
        import importlib

        return getattr(importlib.import_module(self.module), self.name)()

    def describe(self, ref: str) -> PolicyInfo:
        return self._source().describe(ref)

    def files(self, ref: str) -> tuple[Path, list[Path]] | None:
        return self._source().files(ref)

    def load(
        self,
        ref: str,
        *,
        solver: Any,
        device: str,
        n_action_steps: int | None,
        suite: str | None = None,
        rename_map: dict[str, str] | None = None,
    ) -> Any:
        return self._source().load(
            ref, solver=solver, device=device, n_action_steps=n_action_steps, suite=suite, rename_map=rename_map
        )


#: LeRobot's flow-matching policies, ``lerobot:PATH_OR_HUB_ID`` (lerobot itself is imported only on use).
POLICY_SOURCES.register("lerobot")(LazySource("probeflow_eval.policies.lerobot", "LeRobotSource"))
