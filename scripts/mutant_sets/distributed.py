"""Mutants of vibrojax/distributed.py: block offsets, a process's share, the device parts of
its share, the gathers, split_map and side_by_side (several processes simulated in threads)."""

F = "vibrojax/distributed.py"
T = "tests/test_distributed.py::"
GATHERS = T + "test_gathers_over_simulated_processes"
SPLIT = T + "test_split_map_over_simulated_processes_and_devices"
DEVICES = T + "test_over_devices_offsets_the_device_blocks_by_the_part"

MUTANTS = [
    {"name": "dist-block-rounds-up",
     "breaks": "block offsets rounded up: still a balanced tiling, but not [r n / p, (r + 1) "
               "n / p) rounded down (processes of different versions would disagree)",
     "file": F, "old": "return slice(r * n // p, (r + 1) * n // p)",
     "new": "return slice(-(-r * n // p), -(-(r + 1) * n // p))",
     "tests": (T + "test_block_offsets_by_hand_and_against_a_direct_enumeration",)},
    {"name": "dist-share-process-zero",
     "breaks": "every process takes process 0's block",
     "file": F, "old": "return block(n, jax.process_count(), jax.process_index())",
     "new": "return block(n, jax.process_count(), 0)",
     "tests": (T + "test_share_is_this_process_block",)},
    {"name": "dist-device-parts-lose-offset",
     "breaks": "a process's device parts start at item 0, not at its block's offset",
     "file": F,
     "old": "outs.insert(0, fn(slice(part.start + b.start, part.start + b.stop), devices[i]))",
     "new": "outs.insert(0, fn(slice(b.start, b.stop), devices[i]))",
     "tests": (DEVICES, SPLIT)},
    {"name": "dist-device-parts-order",
     "breaks": "the device parts concatenated in dispatch order (last part first)",
     "file": F, "old": "outs.insert(0, fn(", "new": "outs.append(fn(", "tests": (DEVICES,)},
    {"name": "dist-split-map-whole-range",
     "breaks": "split_map: every process maps all items (the gather then repeats them)",
     "file": F, "old": "mine = share(n)", "new": "mine = slice(0, n)", "tests": (SPLIT,)},
    {"name": "dist-split-map-empty-kept",
     "breaks": "split_map: an empty share's stand-in item is gathered with the results",
     "file": F, "old": "parts = [np.asarray(x)[:0] if empty else np.asarray(x) for x in leaves]",
     "new": "parts = [np.asarray(x) for x in leaves]", "tests": (SPLIT,)},
    {"name": "dist-gather-concat-padding-kept",
     "breaks": "gather_concat keeps each process's padding rows",
     "file": F, "old": "parts[i, : sizes[i]] for i in range(len(sizes))",
     "new": "parts[i, :top] for i in range(len(sizes))", "tests": (GATHERS,)},
    {"name": "dist-gather-concat-unpadded",
     "breaks": "gather_concat pads to its own length: unequal shapes for the all-gather",
     "file": F, "old": "padded = np.zeros((max(top, 1),) + x.shape[1:], x.dtype)",
     "new": "padded = np.zeros((max(x.shape[0], 1),) + x.shape[1:], x.dtype)",
     "tests": (GATHERS,)},
    {"name": "dist-gather-sum-max",
     "breaks": "gather_sum takes the maximum over processes",
     "file": F, "old": "_allgather(x).sum(axis=0, dtype=x.dtype)",
     "new": "_allgather(x).max(axis=0)",
     "tests": (GATHERS,)},
    {"name": "dist-gather-any-all",
     "breaks": "gather_any is an AND over processes",
     "file": F, "old": "_allgather(x).any(axis=0)", "new": "_allgather(x).all(axis=0)",
     "tests": (GATHERS,)},
    {"name": "dist-side-by-side-order",
     "breaks": "side_by_side returns the results in reverse order",
     "file": F, "old": "return [f.result() for f in futures]",
     "new": "return [f.result() for f in reversed(futures)]",
     "tests": (T + "test_side_by_side_runs_the_calls_at_once_and_keeps_their_order",)},
]
