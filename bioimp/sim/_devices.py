"""The configuration axis across this process's local devices (sweep chunks and fit starts)."""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec


def count() -> int:
    """Local devices a batch is spread over."""
    return jax.local_device_count()


def padded(n: int) -> int:
    """The smallest multiple of `count` that holds ``n`` configurations."""
    k = count()
    return -(-n // k) * k


def shard(tree):
    """Every leaf's leading (configuration) axis split over the local devices; no-op with one.
    The leading axis must be a multiple of `count` (`padded`)."""
    devices = jax.local_devices()
    if len(devices) == 1:
        return tree
    sharding = NamedSharding(
        Mesh(np.array(devices), ("config",)), PartitionSpec("config")
    )
    return jax.tree_util.tree_map(lambda a: jax.device_put(a, sharding), tree)
