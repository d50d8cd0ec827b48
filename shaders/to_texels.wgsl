// The texel copy of a flat array (gpu/texels.rs): element i of `src` to texel texel_at(i) of
// `dst`, all of them or a window of each row (the attention's k and v of the live slots). A kernel that reads its operand from the copy does so through a texture fetch, which
// lavapipe compiles as one call where a storage load at a lane-varying address is a branch per
// lane and component. ELEMENT is the array's element type, FORMAT the texture's, TEXEL the
// element `v` widened to the vec4 textureStore takes (TexelFormat::wgsl in ops/texels.rs).

struct Params {
    // elements of src
    len: u32,
    // A window of each row (a per-frame number of rows, the grid's y; 0: the whole array, flat):
    // columns `offset .. offset + columns` of rows `src_stride` elements long.
    columns: u32,
    src_stride: u32,
    offset: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> src: array<{{ELEMENT}}>;
@group(0) @binding(2) var dst: texture_storage_2d<{{FORMAT}}, write>;

//#include texels_common

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    var i = gid.x + gid.y * groups.x * 64u;
    if (p.columns != 0u) {
        if (gid.x >= p.columns) {
            return;
        }
        i = gid.y * p.src_stride + p.offset + gid.x;
    }
    if (i >= p.len) {
        return;
    }
    let v = src[i];
    textureStore(dst, texel_at(i), {{TEXEL}});
}
