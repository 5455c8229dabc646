"""On-device symmetric replay: pointer frames, uniform (transition, copy) sampling, demo/online mix."""

from symmgrid_mjx.buffer.replay import (
    BufferFns,
    ReplaySpec,
    ReplayState,
    init,
    insert,
    insert_episodes,
    insert_sequence,
    make_buffer,
    real_capacity,
    sample,
    sample_mixed,
    size,
)

__all__ = [
    "BufferFns", "ReplaySpec", "ReplayState", "init", "insert", "insert_episodes", "insert_sequence",
    "make_buffer", "real_capacity", "sample", "sample_mixed", "size",
]
