"""Ray backend for sweeps: one task per batch, each worker on its own
accelerator when the cluster has GPUs.  The driver writes the batch files
(harness.experiment.sweep), so a batch is finished only once its result is back; a task
whose worker dies is retried by Ray (max_retries)."""
from __future__ import annotations

import os

from harness.experiment import runner

MAX_RETRIES = 3
# Passed on to the workers, so they configure JAX as this process does: its compilation cache, platform
# and every other JAX_* setting (JAX_NUMPY_DTYPE_PROMOTION is part of a program's cache key: a worker
# without it names the program's helpers differently and compiles again what the cache already holds).
WORKER_ENV_PREFIX = "JAX_"
WORKER_ENV = ("XLA_FLAGS",)


def _task(pl: runner.Plan, b: runner.Batch) -> runner.BatchResult:
    """What a Ray task runs (looked up when the backend starts its tasks)."""
    return runner.run_batch(pl, b)


def backend(address: str):
    """A sweep backend on the Ray cluster at `address` ("local": start one here)."""
    import ray

    def run(pl: runner.Plan, todo: list[runner.Batch]):
        if not todo:
            return
        if not ray.is_initialized():
            env = {k: v for k, v in os.environ.items() if k.startswith(WORKER_ENV_PREFIX) or k in WORKER_ENV}
            env.setdefault("JAX_COMPILATION_CACHE_DIR", str(runner.CACHE_DIR))
            ray.init(address=None if address == "local" else address, include_dashboard=False,
                     log_to_driver=False, runtime_env={"env_vars": env}, logging_level="ERROR")
        gpus = ray.cluster_resources().get("GPU", 0)
        task = ray.remote(num_cpus=1, num_gpus=1 if gpus else 0, max_retries=MAX_RETRIES)(_task)
        pl_ref = ray.put(pl)
        refs = {task.remote(pl_ref, b): b for b in todo}
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for r in ready:
                yield refs[r], ray.get(r)

    return run
