"""Every XLA compilation of this process, named: the count `report()["jit_compilations"]` and the benchmarks read.

Listeners on `jax.monitoring` (registered once, at import): a persistent-cache load counts too (it is a program
the run had to obtain, but a cheap one); ``compile_cache_hits`` counts those loads.
"""

from __future__ import annotations

from jax import monitoring

# Every XLA program built in this process, in order: (function name, seconds). A persistent-cache load counts
# too (it is a program the run had to obtain), but cheaply; ``_CACHE_HITS`` counts those loads.
_COMPILE_LOG: list[tuple[str, float]] = []
_CACHE_HITS = [0]


def _on_duration(name: str, secs: float = 0.0, *_args, **kw) -> None:
    if name == "/jax/core/compile/backend_compile_duration":
        _COMPILE_LOG.append((str(kw.get("fun_name", "?")), float(secs)))


def _on_event(name: str, *_args, **_kw) -> None:
    if name == "/jax/compilation_cache/cache_hits":
        _CACHE_HITS[0] += 1


monitoring.register_event_duration_secs_listener(_on_duration)
monitoring.register_event_listener(_on_event)


def compilations() -> int:
    """XLA compilations in this process so far (jit programs and eager ops alike)."""
    return len(_COMPILE_LOG)


def compile_log(since: int = 0) -> list[tuple[str, float]]:
    """``[(function name, seconds), ...]`` of the compilations after the first ``since`` (see `compilations`)."""
    return list(_COMPILE_LOG[since:])


def compile_cache_hits() -> int:
    """Compilations answered by JAX's persistent cache so far (``run.jit_cache``)."""
    return _CACHE_HITS[0]


