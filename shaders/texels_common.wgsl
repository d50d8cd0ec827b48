// Where a flat array's element lives in its texel copy (gpu/texels.rs): element i at texel
// (i % 4096, i / 4096) of a 2-D texture 4096 texels wide.
const TEXEL_ROW_SHIFT: u32 = 12u;

fn texel_at(i: u32) -> vec2<i32> {
    return vec2<i32>(i32(i & ((1u << TEXEL_ROW_SHIFT) - 1u)), i32(i >> TEXEL_ROW_SHIFT));
}
