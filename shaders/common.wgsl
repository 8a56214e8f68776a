// Pieces every kernel shares. WG (the workgroup size) is generated from the Rust constant.

// Invocation index for a 2-D grid of 1-D workgroups (dispatches wider than the
// 65,535-workgroup limit of one dimension spill into y).
fn flat_index(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wid.x + wid.y * nwg.x) * WG + lid;
}
