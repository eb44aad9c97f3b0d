"""Data-parallel trials whose rendezvous store listens on the master address only, not on every interface.

Torch's ``TCPStore`` server (rank 0 of ``init_process_group("env://")``) binds ``::`` whatever ``MASTER_ADDR`` says.
Here rank 0 first starts a multi-tenant store server on a socket listening on exactly ``(MASTER_ADDR,
MASTER_PORT)`` (``master_listen_fd``), which the process group's own store then reuses; every rank connects as
before. Where that socket cannot be opened, torch's default is kept and a warning says so. A rendezvous store
takes commands from whoever connects to it: that is why it must not listen on every interface. See docs/sweeps.md,
"Running, interrupting, resuming" ("A local Ray listens on 127.0.0.1 only").
"""

from __future__ import annotations

import importlib
import socket
import warnings
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

from ray.train.torch import TorchConfig
from ray.train.torch.config import _TorchBackend

# port → (listening socket, TCPStore server handle): kept alive for the life of the worker process.
_HOSTED: dict[int, tuple[socket.socket, Any]] = {}


def host_store_on(address: str, port: int, world_size: int, timeout: timedelta, use_libuv: bool = True) -> None:
    """Start a multi-tenant ``TCPStore`` server listening on ``address:port`` only (idempotent per port)."""
    import torch.distributed as dist

    if port in _HOSTED:
        return
    family = socket.AF_INET6 if ":" in address else socket.AF_INET
    listener = socket.socket(family, socket.SOCK_STREAM)
    try:
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind((address, port))
        listener.listen(128)
        store = dist.TCPStore(address, port, world_size, True, timeout, wait_for_workers=False, multi_tenant=True,
                              master_listen_fd=listener.fileno(), use_libuv=use_libuv)
    except (OSError, RuntimeError, ValueError) as exc:
        listener.close()
        warnings.warn(f"could not bind the DDP rendezvous store to {address}:{port} ({exc}); torch's default "
                      "(every interface) is used for this trial", RuntimeWarning, stacklevel=2)
        return
    _HOSTED[port] = (listener, store)


def bind_store_to_master_address() -> None:
    """In this worker process: make rank 0's ``env://`` store listen on the master address only."""
    # ``torch.distributed.rendezvous`` the attribute is a function; the module is only reachable by name.
    rendezvous = importlib.import_module("torch.distributed.rendezvous")
    original = rendezvous._create_c10d_store
    if getattr(original, "_bound_to_master_address", False):
        return

    def create_store(hostname: str, port: int, rank: int, world_size: int, timeout: timedelta,
                     *args: Any, **kwargs: Any) -> Any:
        if rank == 0 and not rendezvous._torchelastic_use_agent_store():
            use_libuv = bool(args[0]) if args else bool(kwargs.get("use_libuv", True))
            host_store_on(hostname, port, world_size, timeout, use_libuv)
        return original(hostname, port, rank, world_size, timeout, *args, **kwargs)

    create_store._bound_to_master_address = True  # type: ignore[attr-defined]
    rendezvous._create_c10d_store = create_store


class _BoundStoreTorchBackend(_TorchBackend):
    """Ray Train's torch backend, with the rendezvous store bound to the master address on every worker."""

    def on_start(self, worker_group: Any, backend_config: TorchConfig) -> None:
        worker_group.execute(bind_store_to_master_address)
        super().on_start(worker_group, backend_config)


@dataclass
class BoundStoreTorchConfig(TorchConfig):
    """``TorchConfig`` whose process group's store listens on ``MASTER_ADDR`` only (``init_method="env"``)."""

    @property
    def backend_cls(self) -> type[_TorchBackend]:
        return _BoundStoreTorchBackend
