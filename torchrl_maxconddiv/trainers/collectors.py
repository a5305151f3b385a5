"""Who steps the run's envs: a local ``Collector``, or TorchRL's multi-process,
Ray and torch.distributed collectors (``--collector``, ``docs/distributed.md``).

:func:`make_collector` builds the collector of ``config.collector``:

========================  ====================================================
``"local"``               :class:`~torchrl.collectors.Collector` over the run's
                          batched env, in this process (the default).
``"multi"``               :class:`~torchrl.collectors.MultiSyncCollector`, one
                          process per worker.
``"ray"``                 :class:`~torchrl.collectors.distributed.RayCollector`
                          (``sync=True``), one Ray actor per worker, on a local
                          Ray (started and stopped here) or ``ray_address``.
``"distributed"``         :class:`~torchrl.collectors.distributed.DistributedCollector`
                          (``sync=True``, ``launcher="mp"``, gloo), one process
                          per worker.
========================  ====================================================

With ``workers = K`` each worker builds, with a picklable
:class:`WorkerEnvFactory`, its share of the run's env: ``num_envs / K``
consecutive sub-envs, each with the seed it has in the local env, and its own
intrinsic reward transform (the per-env windows live in the worker and never
travel). Every batch is given back in the local layout ``[num_envs, T]``
(worker ``w``'s sub-envs at rows ``w * num_envs / K`` onwards), so the loop,
the logs and the updates see what a local run sees.

Checkpoints (:func:`snapshot_collector`): a local collector's carry the
windows, the carried tensordict and the gymnasium states (exact resume,
:mod:`~torchrl_maxconddiv.trainers.resume`); a remote collector's cannot reach
the workers' envs, so a resumed remote run starts new episodes in new envs
(fresh windows) at the checkpoint's batch boundary, seeded by
:func:`resume_seed`; everything of the main process (networks, optimisers,
replay buffer, logs, RNGs, frame count) resumes exactly.

Examples:
    >>> from torchrl_maxconddiv.trainers import default_config
    >>> config = default_config("mountaincar", "random", num_envs=4)
    >>> [(f.first, f.count) for f in worker_env_factories(config, workers=2)]
    [(0, 2), (2, 2)]
"""

from __future__ import annotations

import dataclasses
import os
import socket
import warnings
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl._utils import seed_generator
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.utils import RandomPolicy
from torchrl.weight_update import SharedMemWeightSyncScheme

from torchrl_maxconddiv.trainers import resume
from torchrl_maxconddiv.trainers.config import RunConfig
from torchrl_maxconddiv.trainers.rewards import make_reward
from torchrl_maxconddiv.trainers.train_env import (
    make_probe_env,
    make_train_env,
    random_policy,
)

__all__ = [
    "CollectorWorkerError",
    "RemoteCollector",
    "WorkerEnvFactory",
    "WorkerRandomPolicy",
    "make_collector",
    "restore_collector",
    "resume_seed",
    "snapshot_collector",
    "sub_env_seeds",
    "worker_env_factories",
]

#: Ray's object store for a Ray started by a run (bytes; Ray's minimum is 75 MB):
#: batches are small, and the default takes 30 % of the machine's memory.
RAY_OBJECT_STORE = 100 * 1024**2
_NOT_A_MODULE = "The policy is not an nn.Module"
_NO_WEIGHTS_YET = "RayCollector iteration started before weight synchronization"
#: What one Ray worker actor asks of its node.
RAY_WORKER_RESOURCES = {"num_cpus": 1, "num_gpus": 0, "memory": 1024**3}


class CollectorWorkerError(RuntimeError):
    """A collector worker died (or its collection failed) during a run.

    The checkpoints written before it are complete: the run continues from the
    last one with ``resume=True`` (``maxconddiv train --out DIR --resume``).
    """


def sub_env_seeds(seed: int, count: int) -> list[int]:
    """The seeds TorchRL's ``set_seed`` gives ``count`` sub-envs of a batched
    env seeded with ``seed``: ``seed``, then each the
    :func:`~torchrl._utils.seed_generator` of the one before."""
    seeds = [int(seed)]
    while len(seeds) < count:
        seeds.append(int(seed_generator(seeds[-1])))
    return seeds


def resume_seed(config: RunConfig, batches: int) -> int:
    """The env seed of a remote run resumed after ``batches`` batches (its new
    envs must not replay the first episodes): ``config.seed`` for a new run,
    ``config.seed + 1_000_003 * batches`` after."""
    return int(config.seed) + 1_000_003 * int(batches)


class WorkerEnvFactory:
    """Builds one worker's share of the run's env (picklable: it travels to
    the worker, which calls it).

    The env is :func:`~torchrl_maxconddiv.trainers.train_env.make_train_env`'s
    with ``count`` sub-envs, the first seeded as sub-env ``first`` of the
    local env, with ``config.method``'s reward built in the worker from the
    config (the same numbers: MaxCondDiv's windows start empty, RE3's encoder
    is drawn from ``config.seed``). Called in another process than the one
    that made it, it also seeds that process's global generators (the random
    policy's and epsilon-greedy's actions) with the same seed.

    Args:
        config: the run's config.
        first (int): the first sub-env's index in the local env.
        count (int): sub-envs of this worker.
        seed (int, optional): the local env's seed (default ``config.seed``;
            :func:`resume_seed` on resume).
    """

    def __init__(
        self, config: RunConfig, first: int, count: int, seed: int | None = None
    ) -> None:
        self.config, self.first, self.count = config, first, count
        base = config.seed if seed is None else seed
        self.seed = sub_env_seeds(base, first + 1)[first]
        self._maker_pid = os.getpid()

    def __call__(self) -> TransformedEnv:
        if os.getpid() != self._maker_pid:  # a worker process: the run's threads
            torch.set_num_threads(self.config.threads)
            resume.seed_everything(self.seed % 2**32)
        probe = make_probe_env(self.config)
        reward = make_reward(self.config, probe)  # the run's seed, not the env's
        probe.close()
        share = dataclasses.replace(self.config, num_envs=self.count, seed=self.seed)
        return make_train_env(share, reward.transform)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}({self.config.env!r}, first={self.first}, "
            f"count={self.count}, seed={self.seed})"
        )


class WorkerRandomPolicy:
    """Builds uniform random actions for a worker's ``count`` sub-envs
    (picklable; a worker's env batch is not the local one)."""

    def __init__(self, config: RunConfig, count: int) -> None:
        self.config, self.count = config, count

    def __call__(self) -> RandomPolicy:
        probe = make_probe_env(self.config)
        spec = probe.action_spec
        probe.close()
        return RandomPolicy(spec.expand(self.count, *spec.shape))


def worker_env_factories(
    config: RunConfig, workers: int | None = None, seed: int | None = None
) -> list[WorkerEnvFactory]:
    """One :class:`WorkerEnvFactory` per worker (``config.workers`` by
    default), splitting the ``num_envs`` sub-envs evenly, in order."""
    workers = config.workers if workers is None else workers
    count = config.num_envs // workers
    return [WorkerEnvFactory(config, w * count, count, seed) for w in range(workers)]


class RemoteCollector:
    """A TorchRL multi-process, Ray or distributed collector, seen by the loop
    as a local one.

    Iterating yields its batches in the local layout (``[num_envs, T]``);
    a worker that dies raises :class:`CollectorWorkerError`;
    :meth:`shutdown` stops the workers and the Ray this run started.

    Args:
        collector: the TorchRL collector.
        kind (str): ``"multi"``, ``"ray"`` or ``"distributed"``.
        workers (int): its workers.
        owns_ray (bool): stop Ray at :meth:`shutdown` (the run started it).
    """

    def __init__(
        self, collector: Any, kind: str, workers: int, *, owns_ray: bool = False
    ) -> None:
        self.collector, self.kind, self.workers = collector, kind, workers
        self.owns_ray = owns_ray
        self.closed = False

    def __iter__(self) -> Iterator[TensorDictBase]:
        iterator = iter(self.collector)
        while True:
            try:
                with warnings.catch_warnings():
                    # the random policy has no weights to send first
                    warnings.filterwarnings("ignore", message=_NO_WEIGHTS_YET)
                    batch = next(iterator)
            except StopIteration:
                return
            except Exception as exc:
                raise CollectorWorkerError(
                    f"--collector {self.kind}: a worker failed during collection "
                    f"({type(exc).__name__}: {_first_line(exc)}). The checkpoints "
                    "written so far are complete: continue the run with --resume."
                ) from exc
            yield local_layout(batch)

    def dead_workers(self) -> list[int]:
        """The workers whose process has ended (``"multi"``, ``"distributed"``;
        Ray reports a dead actor itself)."""
        procs = getattr(self.collector, "procs" if self.kind == "multi" else "jobs", [])
        return [i for i, proc in enumerate(procs) if not proc.is_alive()]

    def update_policy_weights_(self, *args: Any, **kwargs: Any) -> None:
        """Sends the policy's new weights to every worker (first checks that
        they are all alive: TorchRL's multi-process weight update waits for an
        answer from each)."""
        dead = [] if self.kind == "ray" else self.dead_workers()
        if dead:
            raise CollectorWorkerError(
                f"--collector {self.kind}: worker {dead[0]} died. The checkpoints "
                "written so far are complete: continue the run with --resume."
            )
        try:
            self.collector.update_policy_weights_(*args, **kwargs)
        except Exception as exc:
            raise CollectorWorkerError(
                f"--collector {self.kind}: sending the policy's weights failed "
                f"({type(exc).__name__}: {_first_line(exc)}). The checkpoints "
                "written so far are complete: continue the run with --resume."
            ) from exc

    def shutdown(self) -> None:
        """Stops the workers (a dead one is not waited for), then the run's Ray."""
        if self.closed:
            return
        self.closed = True
        try:
            if self.kind == "distributed":
                _shutdown_distributed(self.collector)
            else:
                self.collector.shutdown()
        finally:
            if self.owns_ray:
                import ray

                ray.shutdown()


def local_layout(batch: TensorDictBase) -> TensorDictBase:
    """A stacked ``[workers, envs_per_worker, T]`` batch as ``[num_envs, T]``
    (worker by worker)."""
    if batch.ndim <= 2:
        return batch
    return torch.cat([b.to_tensordict() for b in batch.unbind(0)], 0)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else "no message"


def _shutdown_distributed(collector: Any) -> None:
    """``DistributedCollector.shutdown``, or, when a worker is dead (it would
    wait for its answer forever), the living workers killed."""
    jobs = getattr(collector, "jobs", [])
    if all(job.is_alive() for job in jobs):
        collector.shutdown()
        return
    for job in jobs:
        if job.is_alive():
            job.kill()
        job.join(timeout=10)
    collector._shutdown = True
    if torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("localhost", 0))
        return sock.getsockname()[1]


def _start_ray(config: RunConfig) -> bool:
    """Connects to ``config.ray_address``, or starts a local Ray sized for the
    workers; ``True`` when this run started (so must stop) it. An already
    initialised Ray is used as it is."""
    import ray

    if ray.is_initialized():
        return False
    common = {"include_dashboard": False, "log_to_driver": False}
    if config.ray_address is not None:
        ray.init(address=config.ray_address, **common)
    else:
        ray.init(
            num_cpus=max(config.workers, os.cpu_count() or 1),
            num_gpus=0,
            object_store_memory=RAY_OBJECT_STORE,
            **common,
        )
    return True


def make_collector(
    config: RunConfig,
    policy: Callable | None,
    *,
    frames_per_batch: int,
    total_frames: int,
    env: EnvBase | None = None,
    collector_kwargs: Mapping[str, Any] | None = None,
    frames_done: int = 0,
    batches_done: int = 0,
) -> Collector | RemoteCollector:
    """The collector of ``config.collector`` (see the module docstring).

    Args:
        config: the run's config (``collector``, ``workers``, ``ray_address``).
        policy: the policy (an ``nn.Module`` for the remote collectors, whose
            weights :meth:`update_policy_weights_` sends); ``None``: uniform
            random actions.

    Keyword Args:
        frames_per_batch (int): frames of one batch, all sub-envs together.
        total_frames (int): frames of the whole run.
        env: the run's env (``"local"`` only: it is the one stepped).
        collector_kwargs: more options of the TorchRL collector
            (``init_random_frames``, counted over all workers).
        frames_done (int): frames collected before a resume (the remote
            collectors collect the rest; a local one reads them from the
            checkpoint).
        batches_done (int): batches collected before a resume (the remote
            collectors' new env seed, :func:`resume_seed`).
    """
    kwargs = dict(collector_kwargs or {})
    if config.collector == "local":
        if env is None:
            raise ValueError("the local collector steps the run's env: give env.")
        return Collector(
            env,
            random_policy(env) if policy is None else policy,
            frames_per_batch=frames_per_batch,
            total_frames=total_frames,
            auto_register_policy_transforms=False,
            **kwargs,
        )
    workers = config.workers
    seed = resume_seed(config, batches_done)
    factories = worker_env_factories(config, workers, seed)
    if policy is None:
        policies = {
            "policy_factory": [WorkerRandomPolicy(config, f.count) for f in factories]
        }
    else:
        policies = {"policy": policy}
    remaining = max(total_frames - frames_done, 0)
    if kwargs.get("init_random_frames"):  # what is left of them, all workers
        random_frames = max(int(kwargs["init_random_frames"]) - frames_done, 0)
        kwargs["init_random_frames"] = random_frames
        if config.collector == "multi":  # each of its workers counts its own
            kwargs["init_random_frames"] = random_frames // workers
    with warnings.catch_warnings():
        if policy is None:  # uniform random actions: no weights to send
            warnings.filterwarnings("ignore", message=_NOT_A_MODULE)
        return _make_remote(
            config, policies, factories, frames_per_batch, remaining, kwargs
        )


def _make_remote(config, policies, factories, frames_per_batch, remaining, kwargs):
    workers = config.workers
    policy = policies.get("policy")
    if config.collector == "multi":
        if policy is not None:
            # the workers read the policy's shared-memory weights in place
            # (atomic=False), so the update need not wait for their answers:
            # a worker killed meanwhile cannot hang it
            scheme = SharedMemWeightSyncScheme(sync=False, atomic=False)
            kwargs = {"weight_sync_schemes": {"policy": scheme}, **kwargs}
        collector = MultiSyncCollector(
            factories,
            **policies,
            frames_per_batch=frames_per_batch,
            total_frames=remaining,
            cat_results="stack",
            num_threads=config.threads,
            auto_register_policy_transforms=False,
            **kwargs,
        )
        return RemoteCollector(collector, "multi", workers)
    if config.collector == "ray":
        from torchrl.collectors.distributed import RayCollector

        owns_ray = _start_ray(config)
        try:
            collector = RayCollector(
                factories,
                **policies,
                frames_per_batch=frames_per_batch,
                total_frames=remaining,
                sync=True,
                collector_class=Collector,
                collector_kwargs={"auto_register_policy_transforms": False},
                remote_configs=dict(RAY_WORKER_RESOURCES),
                **kwargs,
            )
            if policy is not None:
                collector.update_policy_weights_()
        except BaseException:
            if owns_ray:
                import ray

                ray.shutdown()
            raise
        return RemoteCollector(collector, "ray", workers, owns_ray=owns_ray)
    if config.collector == "distributed":
        from torchrl.collectors.distributed import DistributedCollector

        collector = DistributedCollector(
            factories,
            **policies,
            frames_per_batch=frames_per_batch,
            total_frames=remaining,
            sync=True,
            launcher="mp",
            backend="gloo",
            tcp_port=_free_port(),
            collector_class=Collector,
            collector_kwargs={"auto_register_policy_transforms": False},
            **kwargs,
        )
        return RemoteCollector(collector, "distributed", workers)
    raise ValueError(f"unknown collector {config.collector!r}.")


def snapshot_collector(collector: Any, env: EnvBase | None) -> dict[str, Any]:
    """The collector's part of a checkpoint.

    A local collector: :func:`~torchrl_maxconddiv.trainers.resume.snapshot_collector`
    (windows, carried tensordict, gymnasium states). A :class:`RemoteCollector`:
    its kind and workers only (the workers' envs stay where they are; a resume
    starts new ones, see the module docstring).
    """
    if isinstance(collector, RemoteCollector):
        return {"remote": collector.kind, "workers": collector.workers}
    return resume.snapshot_collector(collector, env)


def restore_collector(
    collector: Any, env: EnvBase | None, state: Mapping[str, Any]
) -> None:
    """Puts back :func:`snapshot_collector` (nothing for a remote collector,
    built already with the frames and seed of the resume)."""
    remote = isinstance(collector, RemoteCollector)
    saved = state.get("remote")
    if remote != (saved is not None):
        raise ValueError(
            "the checkpoint was written by a "
            f"{'remote' if saved else 'local'} collector, this run's is "
            f"{collector.kind if remote else 'local'}."
        )
    if not remote:
        resume.restore_collector(collector, env, state)
