"""One of several processes that render one image together: ``diffhall render
--distributed`` joins them with ``jax.distributed.initialize`` and splits the pixels
over the devices of all of them; then the same render again through the library, to
report how the image is spread.

Usage: render_processes.py COORDINATOR NUM_PROCESSES PROCESS_ID SCENE.toml OUT
(each process with ``XLA_FLAGS=--xla_force_host_platform_device_count=2``).
The command line writes OUT.cli.npy (process 0 only); every process writes the
whole image it fetched through the library to OUT.PROCESS_ID.npy and prints one
JSON line.
"""

from __future__ import annotations

import json
import sys

from diffhall import cli, sharding


def main() -> None:
    coordinator, num_processes, process_id, scene_path, out = sys.argv[1:6]
    status = cli.main(["render", scene_path, "-o", f"{out}.cli.npy", "--camera", "side",
                       "--distributed", "--coordinator", coordinator,
                       "--num-processes", num_processes, "--process-id", process_id])
    if status != 0:
        sys.exit(status)

    import jax
    import numpy as np

    import diffhall as dh

    image = dh.render(dh.load_scene(scene_path), "side", mesh=sharding.make_mesh())
    np.save(f"{out}.{process_id}.npy", sharding.to_host(image))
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
