"""Run an experiment's steps as Ray tasks: `python -m experiments --ray local|ADDRESS`.

Each step is one task that declares the CPUs it uses (`Step.cpus`: the profile's threads
for training and export, one for recording and evaluation) and pins its torch, OpenCV and
onnxruntime threads to them (`experiments.steps.run_work`), so a task computes what the
sequential path computes. A step is submitted once every step it needs has finished; the
driver (this process) writes each marker as its task returns, so an interrupted run
resumes as the sequential one does.

Artefacts move through the file system, not Ray's object store: every task reads and
writes `--out` directly (tubs of thousands of images, checkpoints, pilots). On a cluster
`--out` must therefore be a folder every node sees at the same path (NFS or another shared
file system); a task on a node that does not see it fails with a line saying so. Only the
steps' small summaries travel back through Ray. docs/experiment.md has the set-up.

`local` starts a Ray instance on this machine for the run and stops it afterwards; an
ADDRESS (`HOST:PORT` of a `ray start --head` node, or `auto`) joins a running cluster.
Ray is the optional extra `cluster` (`pip install '.[cluster]'`).
"""

from __future__ import annotations

import platform
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from experiments.engine import Finished, Started
from experiments.steps import Step, StepContext, critical_path_costs, run_work
from mac_runtime.errors import UserError

# Enough for the steps' summaries (kilobytes); Ray's default takes 30 % of the memory.
LOCAL_OBJECT_STORE_BYTES = 200 * 1024 * 1024


def run_task(step: Step, context: StepContext) -> tuple[dict[str, Any], float]:
    """A step's work inside a Ray worker: refuse an `--out` this node cannot see."""
    if not (Path(context.out) / "profile.json").is_file():
        raise UserError(
            f"{context.out}: not visible on node {platform.node()}; on a cluster --out must "
            "be a folder every node sees at the same path (shared storage)"
        )
    return run_work(step, context)


def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise UserError(
            "--ray needs Ray: pip install 'mac-runtime[cluster]' (or: pip install ray)"
        ) from None
    return ray


class RayExecutor:
    """Steps as Ray tasks on a local instance (`address="local"`) or a running cluster."""

    def __init__(self, address: str = "local") -> None:
        if not address:
            raise UserError("--ray: give local or the ADDRESS of a running Ray cluster")
        self.address = address
        self.name = f"ray {address}"

    def _connect(self, ray: Any) -> bool:
        """Start or join Ray unless this process already has; True if it was done here."""
        if ray.is_initialized():
            return False
        options: dict[str, Any] = {"log_to_driver": False, "configure_logging": False}
        try:
            if self.address == "local":
                ray.init(
                    address="local",
                    include_dashboard=False,
                    object_store_memory=LOCAL_OBJECT_STORE_BYTES,
                    **options,
                )
            else:
                ray.init(address=self.address, **options)
        except (ConnectionError, RuntimeError, ValueError) as error:
            first_line = (str(error).splitlines() or [type(error).__name__])[0]
            raise UserError(
                f"--ray {self.address}: cannot start or join Ray ({first_line})"
            ) from None
        return True

    def execute(
        self, steps: Sequence[Step], context: StepContext, started: Started, finished: Finished
    ) -> None:
        if not steps:
            return
        ray = _import_ray()
        started_here = self._connect(ray)
        try:
            self._run(ray, steps, context, started, finished)
        finally:
            if started_here:
                ray.shutdown()

    def _run(
        self,
        ray: Any,
        steps: Sequence[Step],
        context: StepContext,
        started: Started,
        finished: Finished,
    ) -> None:
        largest = max((node.get("Resources", {}).get("CPU", 0) for node in ray.nodes()), default=0)
        needed = max(step.cpus for step in steps)
        if needed > largest:
            raise UserError(
                f"--ray {self.address}: a step needs {needed} CPUs but the largest node has "
                f"{largest:g}; lower --threads"
            )
        # Workers draw no progress bars: several tasks at once would garble one terminal.
        quiet = StepContext(context.profile, context.out, progress=False)
        task = ray.remote(run_task)
        waiting = list(steps)
        pending = {step.name for step in steps}
        # What the pending steps need and no pending step makes: finished by an earlier run.
        done = {need for step in steps for need in step.needs if need not in pending}
        running: dict[Any, Step] = {}
        # Ray starts queued tasks in the order they were submitted: the longest chain first.
        priority = critical_path_costs(steps)
        try:
            while waiting or running:
                ready = [s for s in waiting if all(need in done for need in s.needs)]
                for step in sorted(ready, key=lambda s: -priority[s.name]):
                    waiting.remove(step)
                    reference = task.options(num_cpus=step.cpus, name=step.name).remote(step, quiet)
                    running[reference] = step
                    started(step)
                if not running:
                    names = ", ".join(step.name for step in waiting)
                    raise UserError(f"steps wait on steps that never run: {names}")
                ready, _ = ray.wait(list(running), num_returns=1)
                for reference in ready:
                    step = running.pop(reference)
                    summary, seconds = self._result(ray, reference, step)
                    finished(step, summary, seconds)
                    done.add(step.name)
        except BaseException:
            for reference in running:
                ray.cancel(reference, force=True)
            raise

    @staticmethod
    def _result(ray: Any, reference: Any, step: Step) -> tuple[dict[str, Any], float]:
        try:
            return ray.get(reference)
        except ray.exceptions.RayTaskError as error:
            cause = getattr(error, "cause", None)
            if isinstance(cause, UserError):
                raise UserError(str(cause)) from None
            detail = cause if cause is not None else error
            first_line = (str(detail).splitlines() or [type(detail).__name__])[0]
            raise UserError(f"step {step.name} failed on Ray: {first_line}") from None
        except ray.exceptions.RayError as error:
            first_line = (str(error).splitlines() or [type(error).__name__])[0]
            raise UserError(f"step {step.name}: Ray lost the task ({first_line})") from None
