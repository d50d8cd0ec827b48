// What winograd_input.wgsl and conv3x3_winograd.wgsl share (pulled in with
// `//#include winograd_common`): the tile (T = {{T}} output cells a side, F(2x2, 3x3) or
// F(4x4, 3x3)), its patch (N = T + 2 input cells a side), the E = N * N element-wise products,
// the parameters and the maps' layout.

const T: u32 = {{T}}u;
const N: u32 = T + 2u;
const E: u32 = N * N;

struct Params {
    channels: u32, // the map's the step reads (input) or writes (output)
    height: u32,
    width: u32,
    tiles_w: u32,
    tiles: u32, // per image
    // E and T * T, passed so that the loops over them keep a run-time trip count: NIR unrolls
    // constant ones, and on lavapipe every storage access of a lane-varying address compiles
    // into a branch per lane, LLVM's time growing faster than their count
    products: u32,
    cells: u32,
    // FLAG_* bits of conv3x3_winograd.wgsl; the input transform's: the padding mode
    flags: u32,
    // Maps of one batch, their tiles one run (the products' rows): the camera encoder's images
    images: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

// Maps channel-blocked ([images, C / 4, H, W] vec4s of four channels, ResNet's) where BLOCKED,
// else channel-first ([images, C, H, W] floats).
const BLOCKED: bool = {{BLOCKED}};

// Where channels 4 c4 .. 4 c4 + 3 of the image of `tile` (in the run of every image's tiles)
// start in a map of c4n vec4 channels: in vec4s where BLOCKED, else in floats (the first of the
// four planes).
fn map_start(tile: u32, c4: u32, c4n: u32) -> u32 {
    let block = (tile / p.tiles) * c4n + c4;
    return select(4u * block, block, BLOCKED) * p.height * p.width;
}

@group(0) @binding(0) var<uniform> p: Params;
