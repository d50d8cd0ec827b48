// The destination-to-source mapping shared by warp.wgsl and roi_mask.wgsl (pulled in with
// `//#include sttf_common`): a slot's sampling map is two vec4 rows `a`, `b` of a 2x3 matrix
// (the host folds CoBEVT's transpose-and-flip into it), from ego cell (row, col) to the source
// cell (row, col) it reads, in pixel units.

fn source_cell(a: vec4<f32>, b: vec4<f32>, pixel: u32, width: u32) -> vec2<f32> {
    let row = f32(pixel / width);
    let col = f32(pixel % width);
    return vec2<f32>(a.x * row + a.y * col + a.z, b.x * row + b.y * col + b.z);
}
