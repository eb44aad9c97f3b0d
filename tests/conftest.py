"""Suite-wide test settings: deterministic, small thread count (CI has 2 cores)."""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "2")

import torch

torch.set_num_threads(min(2, torch.get_num_threads()))
