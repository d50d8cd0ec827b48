// LayerNorm over the last axis of a row-major [rows, cols] matrix, for adapters where loads are
// expensive and subgroup operations cheap (lavapipe). Same contract as layer_norm.wgsl.
//
// A workgroup is one subgroup and walks RPW rows; each lane holds CPL vec4s of a row (lane i
// takes vec4s i, i + SG, ...), so a row is read once, its two statistics are subgroupAdds, and
// gamma and beta are loaded once per workgroup instead of once per row. cols / 4 is a multiple
// of SG.

const SG: u32 = {{SG}}u;
const CPL: u32 = {{CPL}}u; // vec4s of a row per lane: cols / (4 * SG)
const RPW: u32 = {{RPW}}u; // rows per workgroup

//#include layer_norm_common

@compute @workgroup_size(SG)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let n4 = p.cols / 4u;
    let inv_cols = 1.0 / f32(p.cols);
    var g: array<vec4<f32>, CPL>;
    var b: array<vec4<f32>, CPL>;
    //#unroll J {{CPL}}
    g[$J] = gamma[$Ju * SG + lane];
    b[$J] = beta[$Ju * SG + lane];
    //#end
    for (var i = 0u; i < RPW; i++) {
        let row = wg.x * RPW + i;
        if (row >= p.rows) {
            break;
        }
        let base = row * n4 + lane;
        var v: array<vec4<f32>, CPL>;
        var s = vec4<f32>(0.0);
        //#unroll J {{CPL}}
        v[$J] = x[base + $Ju * SG];
        s += v[$J];
        //#end
        // Two passes, mean then centred variance, as PyTorch does.
        let mean = subgroupAdd(s.x + s.y + s.z + s.w) * inv_cols;
        var q = vec4<f32>(0.0);
        //#unroll J {{CPL}}
        {
            let d = v[$J] - mean;
            q += d * d;
        }
        //#end
        let inv_std = inverseSqrt(subgroupAdd(q.x + q.y + q.z + q.w) * inv_cols + p.eps);
        //#unroll J {{CPL}}
        y[base + $Ju * SG] = (v[$J] - mean) * inv_std * g[$J] + b[$J];
        //#end
    }
}
