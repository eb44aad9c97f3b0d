"""Start a local Ray whose every server listens on the loopback interface only: Ray's servers run code for whoever
reaches them.

Ray 2.61 has no bind-address option: its servers listen on 127.0.0.1 exactly when the node IP is 127.0.0.1, which
``ray.init`` keeps only in Ray's single-machine mode (``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` for Ray's child
processes, ``ray_constants.ENABLE_RAY_CLUSTER`` for this one, read when Ray is imported). See docs/sweeps.md,
"Running, interrupting, resuming" ("A local Ray listens on 127.0.0.1 only").
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

LOOPBACK = "127.0.0.1"
#: Ray's single-machine switch (named for Windows / macOS, honoured on Linux too): loopback as the node IP.
SINGLE_MACHINE_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


def start_local_ray(
    *, num_cpus: int, num_gpus: float | None = None, log_to_driver: bool = False,
    env: Mapping[str, str] | None = None, **init_kwargs: Any,
) -> None:
    """``ray.init(address="local", ...)``: a new single-node Ray bound to 127.0.0.1, without dashboard.

    ``env`` is added to the environment the raylet (hence every worker) starts with. Raises RuntimeError
    (after ``ray.shutdown()``) if Ray did not take 127.0.0.1 as the node IP.
    """
    import ray
    from ray._private import ray_constants

    # For ray.init: ``env`` and SINGLE_MACHINE_ENV in os.environ (Ray's processes inherit them) and Ray's
    # ENABLE_RAY_CLUSTER = False (so ray.init keeps 127.0.0.1 as node IP); then both restored.
    values = {**(env or {}), SINGLE_MACHINE_ENV: "0"}
    saved, previous = {key: os.environ.get(key) for key in values}, ray_constants.ENABLE_RAY_CLUSTER
    os.environ.update(values)
    ray_constants.ENABLE_RAY_CLUSTER = False
    try:
        ray.init(address="local", num_cpus=num_cpus, num_gpus=num_gpus, include_dashboard=False,
                 log_to_driver=log_to_driver, _node_ip_address=LOOPBACK, **init_kwargs)
    finally:
        ray_constants.ENABLE_RAY_CLUSTER = previous
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
    node_ip = ray.util.get_node_ip_address()
    if node_ip != LOOPBACK:
        ray.shutdown()
        raise RuntimeError(
            f"the local Ray took node IP {node_ip} instead of {LOOPBACK}, so its servers would listen on every "
            f"interface; it was shut down. This Ray version ({ray.__version__}) may choose the bind address "
            "differently: see orchestrate/local_ray.py."
        )
