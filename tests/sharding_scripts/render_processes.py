"""One of several processes joined by ``jax.distributed.initialize`` that render one
image together, sharded over the devices of all of them.

Usage: render_processes.py COORDINATOR NUM_PROCESSES PROCESS_ID OUT.npy
(each process with ``XLA_FLAGS=--xla_force_host_platform_device_count=2``).
Every process writes the whole image it fetched to OUT.npy with its id appended.
"""

from __future__ import annotations

import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from diffhall import sharding  # noqa: E402


def main() -> None:
    coordinator, num_processes, process_id, out = sys.argv[1:5]
    sharding.initialize_distributed(coordinator, int(num_processes), int(process_id),
                                    initialization_timeout=60)
    import jax
    import numpy as np
    from _scenes import two_view_scene

    import diffhall as dh

    scene = two_view_scene(depth=1)
    mesh = sharding.make_mesh()
    image = dh.render(scene, "side", mesh=mesh)
    local = np.asarray(sharding.to_host(image))
    np.save(f"{out}.{process_id}.npy", local)
    print(json.dumps({
        "process_index": jax.process_index(),
        "process_count": jax.process_count(),
        "global_devices": jax.device_count(),
        "local_devices": jax.local_device_count(),
        "image_devices": len(image.sharding.device_set),
        "fully_addressable": bool(image.is_fully_addressable),
    }))
    jax.distributed.shutdown()


if __name__ == "__main__":
    main()
