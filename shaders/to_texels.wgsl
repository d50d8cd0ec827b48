// The texel copy of a flat array (gpu/texels.rs): element i of `src` to texel texel_at(i) of
// `dst`: vec4s into an rgba32float texture (VEC4), scalars into an r32float one, or u32 vec4s
// (f16 pairs) into an rgba32uint one (UINT). A kernel that
// reads its operand from the copy does so through a texture fetch, which lavapipe compiles as
// one call where a storage load at a lane-varying address is a branch per lane and component.

struct Params {
    // elements of src
    len: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
//#if {{UINT}}
@group(0) @binding(1) var<storage, read> src: array<vec4<u32>>;
@group(0) @binding(2) var dst: texture_storage_2d<rgba32uint, write>;
//#else
//#if {{VEC4}}
@group(0) @binding(1) var<storage, read> src: array<vec4<f32>>;
@group(0) @binding(2) var dst: texture_storage_2d<rgba32float, write>;
//#else
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var dst: texture_storage_2d<r32float, write>;
//#endif
//#endif

//#include texels_common

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = gid.x + gid.y * groups.x * 64u;
    if (i >= p.len) {
        return;
    }
//#if {{UINT}}
    textureStore(dst, texel_at(i), src[i]);
//#else
//#if {{VEC4}}
    textureStore(dst, texel_at(i), src[i]);
//#else
    textureStore(dst, texel_at(i), vec4<f32>(src[i], 0.0, 0.0, 0.0));
//#endif
//#endif
}
