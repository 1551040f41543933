"""Where a run's parallel work runs (`engine`): in this process (`LocalEngine`, the default) or as
tasks of Ray actors on a cluster (`RayEngine`, `engine=ray`; docs/cluster.md).

Three stages hand their work to the engine in chunks: matching (chunks of pairs), the refiner's
image features (one image per task, written to the feature store) and refinement (the chunks of
`refine.chunk_observations`). Mapping, bundle adjustment and topology adjustment stay in the
driver. A chunk computes the same thing wherever it runs, in the same precision, so a cluster run
builds the same model as a local one.

A stage describes its worker as a `Work`: a module-level `build` function or class and picklable `args`
that make the object one worker holds (the matcher, the refiner: loaded once per worker, kept for
later calls); `Engine.map(work, method, items, shared)` calls `method(item, *shared)` on it for
every item and yields `(index, result)` as results come in (the local engine: in order, on the
object the stage built in this process). `shared` values go to every call (Ray: through the object
store, once).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Sequence

from .options import require

log = logging.getLogger("dfsfm")

ENGINES = ("local", "ray")


@dataclass(frozen=True)
class EngineSettings:
    """`engine`, checked: `local` (this process) or `ray` (actors of a Ray cluster)."""

    name: str = "local"  # one of ENGINES
    address: str | None = None  # ray: None starts a local Ray; "auto", "HOST:PORT" (GCS), "ray://HOST:10001" join one
    num_workers: int = 2  # ray: actors per stage
    num_cpus_per_worker: float = 1.0  # ray: CPUs each actor asks for (and its torch threads)
    num_gpus_per_worker: float = 0.0  # ray: GPUs each actor asks for; > 0: its models run on cuda
    chunk_pairs: int = 16  # ray: pairs per matching task (a multiple of the matcher's batch)

    @classmethod
    def from_config(cls, engine) -> "EngineSettings":
        """From the `engine` section (None: local)."""
        if engine is None:
            return cls()
        name = engine.get("name", "local")
        require(name, "engine.name", lambda v: v in ENGINES, f"one of {', '.join(ENGINES)}", number=False)
        if name == "local":
            return cls()
        address = engine.get("address")
        require(address, "engine.address", lambda v: v is None or (isinstance(v, str) and v.strip() != ""),
                "null (a local Ray), auto, HOST:PORT or ray://HOST:PORT", number=False)
        workers = engine.get("num_workers", cls.num_workers)
        require(workers, "engine.num_workers", lambda v: isinstance(v, int) and v >= 1, "an integer >= 1")
        cpus = engine.get("num_cpus_per_worker", cls.num_cpus_per_worker)
        require(cpus, "engine.num_cpus_per_worker", lambda v: v > 0, "a number > 0")
        gpus = engine.get("num_gpus_per_worker", cls.num_gpus_per_worker)
        require(gpus, "engine.num_gpus_per_worker", lambda v: v >= 0, "a number >= 0 (0: CPU only)")
        chunk = engine.get("chunk_pairs", cls.chunk_pairs)
        require(chunk, "engine.chunk_pairs", lambda v: isinstance(v, int) and v >= 1, "an integer >= 1")
        return cls(str(name), None if address is None else str(address).strip(), int(workers), float(cpus),
                   float(gpus), int(chunk))

    @property
    def device(self) -> str | None:
        """The device of the workers' models: cuda where they hold GPUs; None: as configured (local)."""
        if self.name == "local":
            return None
        return "cuda" if self.num_gpus_per_worker > 0 else "cpu"


@dataclass(frozen=True)
class Work:
    """What one worker holds for a stage: `build(*args)` makes it, once per worker. `build` is a
    module-level function or class (Ray imports it by name on the workers); `args` must pickle. `key` names
    the worker pool (e.g. "matcher", "refiner"): later calls with the same key reuse its workers."""

    key: str
    build: Callable
    args: tuple = ()


class LocalEngine:
    """Everything in this process: a stage's work runs on the object it built here, chunk after
    chunk, in order (what a run did before engines existed)."""

    name = "local"
    distributed = False
    workers = 1

    def __init__(self, settings: EngineSettings | None = None):
        self.settings = settings or EngineSettings()
        self._objects: dict[str, Any] = {}

    def map(self, work: Work, method: str, items: Sequence, shared: tuple = (), local=None
            ) -> Iterator[tuple[int, Any]]:
        """`(k, getattr(worker, method)(items[k], *shared))` for every k, in order. `local`: the worker
        object already built in this process (else `work` builds one, once per key)."""
        obj = local if local is not None else self._worker(work)
        call = getattr(obj, method)
        for k, item in enumerate(items):
            yield k, call(item, *shared)

    def _worker(self, work: Work):
        if work.key not in self._objects:
            self._objects[work.key] = work.build(*work.args)
        return self._objects[work.key]

    def release(self, key: str) -> None:
        """Drop the worker of `key` (its models' memory goes back)."""
        self._objects.pop(key, None)

    def describe(self) -> dict:
        """What summary.json records of the engine."""
        return {"name": self.name}

    def close(self) -> None:
        self._objects.clear()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _Holder:
    """The Ray actor of a worker: builds the stage's object once and calls its methods."""

    def __init__(self, build: Callable, args: tuple, threads: int):
        import torch

        torch.set_num_threads(max(1, threads))
        self.obj = build(*args)

    def call(self, method: str, item, *shared):
        return getattr(self.obj, method)(item, *shared)

    def node(self) -> str:
        """The id of the Ray node this actor runs on (for the record of where a pool ran)."""
        import ray

        return ray.get_runtime_context().get_node_id()


class RayEngine:
    """Chunks as tasks of Ray actors: `num_workers` actors per worker pool (`Work.key`), each asking
    for `num_cpus_per_worker` CPUs and `num_gpus_per_worker` GPUs. Each actor gets the next chunk
    when it finishes one; results are yielded as they come in, with their index (a stage puts them
    back in order). The actors of a pool are spread over the cluster's nodes (Ray's SPREAD
    strategy: on one node they all land there). Ray is started here (`address=None`: a new local
    Ray of this machine's cores, at least the workers' CPUs) or joined (`auto`, `HOST:PORT`,
    `ray://...`), and `close` disconnects from it only when this engine called `ray.init`: a local
    Ray it started ends with it, a cluster it joined keeps running; a Ray this process runs already
    is used as it is.

    `placement` records where each pool's actors ran: {key: {"actors", "nodes" (distinct),
    "actors_by_node" {node id: actors}}}, asked of each actor once (`_Holder.node`, queued behind
    its build) and read when the pool is released."""

    name = "ray"
    distributed = True

    def __init__(self, settings: EngineSettings):
        try:
            import ray
        except ImportError as e:  # a ValueError names the option: the run stops before anything runs
            raise ValueError(f"engine=ray needs the ray package (pip install ray): {e}") from e
        self.settings = settings
        self._ray = ray
        self._pools: dict[str, list] = {}
        self._nodes: dict[str, list] = {}  # key: each actor's `node()` reference, read by `release`
        self.placement: dict[str, dict] = {}
        self.started = False
        if not ray.is_initialized():
            kwargs: dict = {"include_dashboard": False, "log_to_driver": True, "logging_level": logging.WARNING,
                            "configure_logging": True}
            if settings.address is None:  # a new local Ray, never a cluster `ray start` left on this node
                cores = os.cpu_count() or 1
                need = settings.num_workers * settings.num_cpus_per_worker
                kwargs.update(address="local", num_cpus=max(cores, int(need + 0.999)))  # every worker fits
            else:
                kwargs["address"] = settings.address
            try:
                ray.init(**kwargs)
            except Exception as e:  # noqa: BLE001 - a cluster that cannot be reached: the option's error
                hint = _TOKEN_HINT if _refused_token(e) else ""
                raise ValueError(f"engine.address={settings.address}: Ray did not start or connect: "
                                 f"{type(e).__name__}: {e}{hint}") from e
            self.started = True
        self.workers = settings.num_workers

    def _pool(self, work: Work) -> list:
        if work.key not in self._pools:
            s = self.settings
            actor = self._ray.remote(_Holder).options(num_cpus=s.num_cpus_per_worker, num_gpus=s.num_gpus_per_worker,
                                                      scheduling_strategy="SPREAD")
            threads = max(1, int(s.num_cpus_per_worker))
            actors = [actor.remote(work.build, work.args, threads) for _ in range(s.num_workers)]
            self._pools[work.key] = actors
            self._nodes[work.key] = [a.node.remote() for a in actors]  # answered once each actor is built
        return self._pools[work.key]

    def _record_placement(self, key: str, wait_s: float = 5.0) -> None:
        """`placement[key]` from the actors' answers. An actor still building after `wait_s` (one
        that got no task) or one that died is left out of `actors_by_node`, not waited for."""
        refs = self._nodes.pop(key, [])
        if not refs:
            return
        ray = self._ray
        ready, _ = ray.wait(refs, num_returns=len(refs), timeout=wait_s)
        by_node: dict[str, int] = {}
        for ref in ready:
            try:
                node = ray.get(ref)
            except Exception:  # noqa: BLE001 - an actor whose build failed: the stage reports that
                continue
            by_node[node] = by_node.get(node, 0) + 1
        self.placement[key] = {"actors": len(refs), "nodes": len(by_node), "actors_by_node": by_node}

    def map(self, work: Work, method: str, items: Sequence, shared: tuple = (), local=None
            ) -> Iterator[tuple[int, Any]]:
        """`(k, result of items[k])` as the actors finish them; `local` is not used (the actors
        build their own)."""
        if not len(items):
            return
        ray = self._ray
        actors = self._pool(work)
        refs = tuple(ray.put(v) for v in shared)  # once, whatever the number of tasks
        todo = iter(enumerate(items))
        running: dict = {}

        def submit(actor) -> None:
            nxt = next(todo, None)
            if nxt is not None:
                k, item = nxt
                running[actor.call.remote(method, item, *refs)] = (k, actor)

        for actor in actors:  # two in flight per actor: the next chunk waits on the worker, not on the driver
            submit(actor)
            submit(actor)
        try:
            while running:
                done, _ = ray.wait(list(running), num_returns=1)
                k, actor = running.pop(done[0])
                result = ray.get(done[0])
                submit(actor)
                yield k, result
        finally:
            for ref in running:  # an error or a consumer that stopped: nothing left running for it
                try:
                    ray.cancel(ref)
                except Exception:  # noqa: BLE001 - a task that finished meanwhile, a cluster gone
                    pass

    def release(self, key: str) -> None:
        """End the actors of `key` (their models' memory, and GPUs, go back to the cluster), after
        recording where they ran."""
        try:
            self._record_placement(key)
        except Exception:  # noqa: BLE001 - the record only
            log.debug("ray: the nodes of the %s workers are not known", key, exc_info=True)
        for actor in self._pools.pop(key, []):
            self._ray.kill(actor)

    def describe(self) -> dict:
        """What summary.json records of the engine: the settings, the cluster's live nodes, CPUs
        and GPUs, and `placement`. A run takes this dict before its stages; `placement` is the
        engine's own dict, filled in as each pool is released, so the summary written at the end
        says where the matcher's and the refiner's actors ran."""
        s = self.settings
        out = {"name": self.name, "address": s.address, "workers": s.num_workers,
               "num_cpus_per_worker": s.num_cpus_per_worker, "num_gpus_per_worker": s.num_gpus_per_worker,
               "chunk_pairs": s.chunk_pairs, "placement": self.placement}
        try:
            resources = self._ray.cluster_resources()
            out["cluster"] = {"nodes": len([n for n in self._ray.nodes() if n.get("Alive")]),
                              "cpus": resources.get("CPU", 0.0), "gpus": resources.get("GPU", 0.0)}
        except Exception:  # noqa: BLE001 - the record only
            pass
        return out

    def close(self) -> None:
        """End every actor; shut Ray down when this engine started it."""
        for key in list(self._pools):
            try:
                self.release(key)
            except Exception:  # noqa: BLE001 - a cluster already gone
                log.debug("ray: ending the %s workers failed", key, exc_info=True)
        if self.started and self._ray.is_initialized():
            self._ray.shutdown()
        self.started = False

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


_TOKEN_HINT = ("; the cluster asks for its token (Ray's token authentication), which Ray sends to an address "
               "given as HOST:PORT only with RAY_AUTH_MODE=token in the environment (the token in "
               "~/.ray/auth_token or RAY_AUTH_TOKEN); engine.address=auto on a node of the cluster sends it")


def _refused_token(e: BaseException | None) -> bool:
    """Whether a failed connection was the cluster refusing a missing token. Ray's own message is
    the cause of the cause, below a ConnectionError that names only the address."""
    seen: set[int] = set()
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if type(e).__name__ == "AuthenticationError" or "InvalidAuthToken" in str(e):
            return True
        e = e.__cause__ or e.__context__
    return False


def make_engine(settings: EngineSettings) -> LocalEngine | RayEngine:
    """The engine of `settings` (Ray started or joined here for `ray`)."""
    return RayEngine(settings) if settings.name == "ray" else LocalEngine(settings)


def chunked(items: Sequence, size: int) -> list:
    """`items` in consecutive chunks of `size` (the last one shorter)."""
    size = max(1, int(size))
    return [items[k:k + size] for k in range(0, len(items), size)]
