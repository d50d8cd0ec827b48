// FAX's cross-view attention (CrossWinAttention) for any adapter: BEV queries in windows of
// q_win, against the keys of every camera in the paired image window (WINDOW: a block of
// k_win cells) or grid cell (GRID: cells k_win apart, dilated), paired by their flat window
// index; softmax over all cameras' keys jointly; the result averaged over the query's cameras
// (level 0 gives each camera its own query of the same BEV cell). Online softmax, so the
// scores are never stored.
// Q [agents, q_cams, H*W, heads*dh], K and V [agents, k_cams, h*w, heads*dh] token rows;
// out [agents, H*W, heads*dh]. One invocation per (BEV cell, head, agent).

const DH4: u32 = {{DH4}}u; // dim_head / 4

//#include cross_attention_common

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let cells = p.bev_height * p.bev_width;
    let cell = gid.x;
    let head = gid.y;
    let agent = gid.z;
    if (cell >= cells || head >= p.heads || agent >= p.agents) {
        return;
    }
    let row4 = p.heads * DH4; // vec4s per token row
    // The cell's query window and the paired key window, by flat window index.
    let window = (cell / p.bev_width / p.q_win_h) * (p.bev_width / p.q_win_w) + (cell % p.bev_width) / p.q_win_w;
    let windows_w = p.feat_width / p.k_win_w;
    let kx = window / windows_w;
    let ky = window % windows_w;
    // Grid cells are k_win apart: row i * (h / k_win_h) + kx.
    let steps_h = p.feat_height / p.k_win_h;
    let steps_w = p.feat_width / p.k_win_w;
    let feat_area = p.feat_height * p.feat_width;
    var total: array<vec4<f32>, DH4>;
    for (var cq = 0u; cq < p.q_cams; cq++) {
        let qbase = ((agent * p.q_cams + cq) * cells + cell) * row4 + head * DH4;
        var qv: array<vec4<f32>, DH4>;
        for (var d = 0u; d < DH4; d++) {
            qv[d] = q[qbase + d];
        }
        var run_max = -3.0e38;
        var run_sum = 0.0;
        var acc: array<vec4<f32>, DH4>;
        for (var c = 0u; c < p.k_cams; c++) {
            let cam_base = (agent * p.k_cams + c) * feat_area;
            for (var i = 0u; i < p.k_win_h; i++) {
                let r = select(kx * p.k_win_h + i, i * steps_h + kx, p.grid != 0u);
                for (var j = 0u; j < p.k_win_w; j++) {
                    let col = select(ky * p.k_win_w + j, j * steps_w + ky, p.grid != 0u);
                    let kbase = (cam_base + r * p.feat_width + col) * row4 + head * DH4;
                    var s = 0.0;
                    for (var d = 0u; d < DH4; d++) {
                        s += dot(qv[d], k[kbase + d]);
                    }
                    s *= p.scale;
                    let m = max(run_max, s);
                    let correction = exp(run_max - m);
                    let w = exp(s - m);
                    run_sum = run_sum * correction + w;
                    for (var d = 0u; d < DH4; d++) {
                        acc[d] = acc[d] * correction + w * v[kbase + d];
                    }
                    run_max = m;
                }
            }
        }
        for (var d = 0u; d < DH4; d++) {
            total[d] += acc[d] / run_sum;
        }
    }
    let obase = (agent * cells + cell) * row4 + head * DH4;
    for (var d = 0u; d < DH4; d++) {
        out[obase + d] = total[d] / f32(p.q_cams);
    }
}
