// FAX's cross-view attention for adapters where subgroup shuffles are cheap and loads are not
// (lavapipe). Same contract as cross_attention.wgsl.
//
// A workgroup is one subgroup: QPL query rows per lane, all of one (agent, window, head), so
// every lane walks the same keys (every camera's keys of the paired window or grid cell); each
// key's k and v are loaded once per subgroup, lane d loading vec4 d (d < DH4 <= SG), and taken
// by every lane with subgroupShuffle. A lane's QPL rows are QPL / QC BEV cells times the QC
// query cameras of each (QC = q_cams: 1, 2 or 4), so the mean over cameras stays in the lane.
// Keys go KB at a time: their scores first, then one rescale of the running sums.

const SG: u32 = {{SG}}u;
const DH4: u32 = {{DH4}}u; // dim_head / 4, at most SG
const QPL: u32 = {{QPL}}u; // query rows a lane (ops::cross_attention)
const QC: u32 = {{QC}}u; // query cameras per cell
const CPL: u32 = QPL / QC; // cells per lane
const KB: u32 = {{KB}}u; // keys a block

//#include cross_attention_common

//#include attention_block_common

@compute @workgroup_size(SG)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let cells = p.bev_height * p.bev_width;
    let windows_w = p.bev_width / p.q_win_w;
    let windows = (p.bev_height / p.q_win_h) * windows_w;
    let window = wg.z % windows;
    let agent = wg.z / windows;
    let head = wg.y;
    let per_window = p.q_win_h * p.q_win_w;
    let row4 = p.heads * DH4;
    let piece = lane % DH4;

    // This lane's cells (clamped copies past the window's end are computed, not stored).
    var cell: array<u32, CPL>;
    var live: array<bool, CPL>;
    //#unroll J {{CPL}}
    {
        let c = wg.x * SG * CPL + lane * CPL + $Ju;
        live[$J] = c < per_window;
        let cw = min(c, per_window - 1u);
        let y = (window / windows_w) * p.q_win_h + cw / p.q_win_w;
        let x = (window % windows_w) * p.q_win_w + cw % p.q_win_w;
        cell[$J] = y * p.bev_width + x;
    }
    //#end
    // Query t: cell t / QC, camera t % QC. The queries' loads in a rolled loop (run-time trip
    // counts: NIR unrolls constant ones), as attention_subgroup.wgsl's: on lavapipe each storage
    // access of a lane-varying address is a branch per lane and component, and unrolled these
    // QPL * DH4 took LLVM 4.5 s of the kernel's 7-8 s (CPL 4; Zen 5 EPYC, Mesa 25). The
    // outputs' stores stay unrolled: rolled, the accumulators move to memory and the kernel
    // ran 5-10 % slower.
    var qv: array<array<vec4<f32>, DH4>, QPL>;
    for (var t = 0u; t < p.queries_per_lane; t++) {
        let base = ((agent * QC + t % QC) * cells + cell[t / QC]) * row4 + head * DH4;
        for (var d = 0u; d < p.dim4; d++) {
            qv[t][d] = q[base + d] * p.scale;
        }
    }

    // The paired key window (or grid cell).
    let kwin_w = p.feat_width / p.k_win_w;
    let kx = window / kwin_w;
    let ky = window % kwin_w;
    let steps_h = p.feat_height / p.k_win_h;
    let per_cam = p.k_win_h * p.k_win_w;
    let total = p.k_cams * per_cam;
    let feat_area = p.feat_height * p.feat_width;

    var run_max: array<f32, QPL>;
    var run_sum: array<f32, QPL>;
    var acc: array<array<vec4<f32>, DH4>, QPL>;
    var no_bias: array<f32, QPL>; // zeros: FAX's attention has no position bias
    //#unroll T {{QPL}}
    run_max[$T] = -3.0e38;
    //#end
    for (var k0 = 0u; k0 < total; k0 += KB) {
        var rows: array<u32, KB>;
        var ok: array<bool, KB>;
        //#unroll K {{KB}}
        {
            let key = min(k0 + $Ku, total - 1u);
            ok[$K] = k0 + $Ku < total;
            let cam = key / per_cam;
            let i = (key % per_cam) / p.k_win_w;
            let j = key % p.k_win_w;
            let r = select(kx * p.k_win_h + i, i * steps_h + kx, p.grid != 0u);
            let col = select(ky * p.k_win_w + j, j * kwin_w + ky, p.grid != 0u);
            rows[$K] = ((agent * p.k_cams + cam) * feat_area + r * p.feat_width + col) * row4 + head * DH4;
        }
        //#end
        var s: array<array<f32, KB>, QPL>;
        //#unroll K {{KB}}
        {
            let kpiece = k[rows[$K] + piece];
            var kd: array<vec4<f32>, DH4>;
            //#unroll D {{DH4}}
            kd[$D] = subgroupShuffle(kpiece, $Du);
            //#end
            let sk = key_scores(&qv, &kd, &no_bias);
            //#unroll T {{QPL}}
            s[$T][$K] = select(-3.0e38, sk[$T], ok[$K]);
            //#end
        }
        //#end
        var wt: array<array<f32, KB>, QPL>;
        //#unroll T {{QPL}}
        {
            var m = run_max[$T];
            //#unroll K {{KB}}
            m = max(m, s[$T][$K]);
            //#end
            let correction = exp(run_max[$T] - m);
            var sum = run_sum[$T] * correction;
            //#unroll K {{KB}}
            wt[$T][$K] = select(0.0, exp(s[$T][$K] - m), ok[$K]);
            sum += wt[$T][$K];
            //#end
            run_sum[$T] = sum;
            run_max[$T] = m;
            //#unroll D {{DH4}}
            acc[$T][$D] *= correction;
            //#end
        }
        //#end
        var vp: array<vec4<f32>, KB>;
        //#unroll K {{KB}}
        vp[$K] = v[rows[$K] + piece];
        //#end
        //#unroll D {{DH4}}
        {
            var vd: array<vec4<f32>, KB>;
            //#unroll K {{KB}}
            vd[$K] = subgroupShuffle(vp[$K], $Du);
            //#end
            weigh_values(&acc, $Du, &wt, &vd);
        }
        //#end
    }
    //#unroll J {{CPL}}
    if (live[$J]) {
        let base = (agent * cells + cell[$J]) * row4 + head * DH4;
        //#unroll D {{DH4}}
        {
            var total_v = vec4<f32>(0.0);
            //#unroll C {{QC}}
            total_v += acc[$Ju * QC + $Cu][$D] / run_sum[$Ju * QC + $Cu];
            //#end
            out[base + $Du] = total_v / f32(QC);
        }
        //#end
    }
    //#end
}
