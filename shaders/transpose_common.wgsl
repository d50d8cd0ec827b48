// The parameters shared by transpose.wgsl and transpose_tiles.wgsl (pulled in with
// `//#include transpose_common`): each [rows, cols] matrix of a batch becomes [cols, rows].

struct Params {
    batch: u32,
    rows: u32,
    cols: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
