// What the subgroup attentions (attention_subgroup.wgsl, cross_attention_subgroup.wgsl) share,
// pulled in with `//#include attention_block_common` after their constants: one key's scores
// and a block's weighted values for a lane's QPL queries, DH4 vec4s a head, KB keys a block
// (defines of the including kernel). Functions called with constant arguments, which NIR
// inlines back (the same code): naga's WGSL front end is quadratic in a function's
// expressions, and unrolled in main these kernels took 30-106 ms to parse. Pointers to whole
// variables only: naga 30's SPIR-V writer fails on a pointer argument to an array element.

// One key's scores against the lane's queries: bias plus q_j . k (k piece by piece in kd).
fn key_scores(q: ptr<function, array<array<vec4<f32>, DH4>, QPL>>,
              kd: ptr<function, array<vec4<f32>, DH4>>,
              bias: ptr<function, array<f32, QPL>>) -> array<f32, QPL> {
    var s: array<f32, QPL>;
    //#unroll J {{QPL}}
    {
        var e = (*bias)[$J];
        //#unroll D {{DH4}}
        e += dot((*q)[$J][$D], (*kd)[$D]);
        //#end
        s[$J] = e;
    }
    //#end
    return s;
}

// Dimension piece d of every query's accumulator takes the block's keys' values (vd: piece d
// of each key's v), weighted.
fn weigh_values(acc: ptr<function, array<array<vec4<f32>, DH4>, QPL>>, d: u32,
                wt: ptr<function, array<array<f32, KB>, QPL>>,
                vd: ptr<function, array<vec4<f32>, KB>>) {
    //#unroll J {{QPL}}
    {
        var a = (*acc)[$J][d];
        //#unroll K {{KB}}
        a += (*wt)[$J][$K] * (*vd)[$K];
        //#end
        (*acc)[$J][d] = a;
    }
    //#end
}
