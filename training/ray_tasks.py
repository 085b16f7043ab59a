"""Ray, optional (``pip install -e ".[ray]"``): importing it with a clear error, a local instance, and
:func:`ray_map`, ``fn`` over ``items`` as Ray tasks (``training.runner``'s ``backend="ray"``). The
RLlib training on top of it is :mod:`training.ray_backend`.

Ray is imported lazily: this module imports without it, and every entry point raises
:class:`RayUnavailableError` (an ImportError and a ValueError) naming the extra when it is missing.
"""

from __future__ import annotations

import os

import numpy as np

INSTALL_HINT = 'pip install -e ".[ray]"'
#: The most CPUs this module asks Ray for by default (the machine is shared).
DEFAULT_NUM_CPUS = 2


class RayUnavailableError(ImportError, ValueError):
    """ray (or RLlib's torch) is not installed. Also a ValueError, so the CLIs report it as bad input."""


def import_ray():
    try:
        import ray
    except ImportError as exc:
        raise RayUnavailableError(f"the Ray backend needs the ray extra: {INSTALL_HINT} (in its own venv: "
                                  f"ray[rllib] pins gymnasium 1.2.2); import failed: {exc}") from exc
    return ray


def check_int(name: str, value, low: int, high: int | None = None) -> int:
    ok = isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value >= low
    if not ok or (high is not None and value > high):
        rng = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise ValueError(f"{name} must be an integer {rng}, got {value!r}")
    return int(value)


def init_ray(num_cpus: int | None):
    """A local Ray instance with ``num_cpus`` logical CPUs (default min(2, cores)); an instance that is
    already running is reused as it is."""
    ray = import_ray()
    if num_cpus is None:
        num_cpus = min(DEFAULT_NUM_CPUS, os.cpu_count() or 1)
    num_cpus = check_int("num_cpus", num_cpus, 1)
    if not ray.is_initialized():
        ray.init(num_cpus=num_cpus, include_dashboard=False, ignore_reinit_error=True, log_to_driver=False,
                 configure_logging=True, logging_level="ERROR")
    return ray


def ray_map(fn, items, num_cpus: int | None = None) -> list:
    """``[fn(x) for x in items]`` as Ray tasks (one CPU each) on a local Ray instance.

    Args:
        fn: a picklable callable of one argument (a module-level function is pickled by reference:
            the workers import its module).
        items: the arguments; each is serialised to its task, so a task gets its own copy.
        num_cpus: logical CPUs of the Ray instance started here (default min(2, cores)); ignored
            when Ray is already initialised in this process.

    Returns:
        The results in the order of ``items``. A task's exception is raised here (Ray's
        ``RayTaskError`` is also an instance of the original exception class).

    Raises:
        RayUnavailableError: ray is not installed (an ImportError and a ValueError; the message
            names the extra).
        ValueError: ``fn`` is not callable or ``num_cpus`` is not an integer >= 1.
    """
    if not callable(fn):
        raise ValueError(f"fn must be callable, got {type(fn).__name__}")
    ray = init_ray(num_cpus)
    remote = ray.remote(num_cpus=1)(_apply)
    fn_ref = ray.put(fn)  # one copy in the object store, not one per task
    return ray.get([remote.remote(fn_ref, x) for x in list(items)])


def _apply(fn, item):
    """The Ray task: ``ray.remote`` takes Python functions only, ``fn`` may be any picklable callable."""
    return fn(item)
