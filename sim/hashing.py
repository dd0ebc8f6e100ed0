"""Integer hashing shared by the stages that need fixed, arch-independent pseudo-random keys
(the colouring's priorities in sim/impulses.py, the emitter's trial positions in sim/emission.py)."""
import taichi as ti


@ti.func
def hash_u32(x):
    """lowbias32 (C. Wellons): an integer hash with good avalanche, the same on every arch."""
    h = ti.cast(x, ti.u32)
    h ^= h >> ti.u32(16)
    h *= ti.u32(0x7FEB352D)
    h ^= h >> ti.u32(15)
    h *= ti.u32(0x846CA68B)
    h ^= h >> ti.u32(16)
    return h
