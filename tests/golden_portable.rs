//! The golden suite's whole-frame cases on the portable profile (SHADER_F16 and subgroups
//! switched off: the kernels every GPU runs today), against the same reference tensors and
//! tolerances as on the default profile: the tiny models' cases (both CoMoE configurations,
//! camera scenes of 1 to 3 agents and resized images) and one full-size case.

mod common;

use cobevmoe::Engine;
use common::goldens::{check_camera_case, check_case, Extra};
use common::{fallback_ctx, golden, repo};

#[test]
fn tiny_goldens_on_the_portable_profile() {
    let mut engine = Engine::load(fallback_ctx(), golden("tiny.safetensors")).unwrap();
    for case in common::TINY_CASES {
        check_case(&mut engine, case, Extra { experts: true });
    }
    let mut engine = Engine::load(fallback_ctx(), golden("tiny_static.safetensors")).unwrap();
    for case in ["tiny_static_rot30", "tiny_static_five_agents"] {
        check_case(&mut engine, case, Extra { experts: true });
    }
}

#[test]
fn tiny_camera_goldens_on_the_portable_profile() {
    let mut engine = Engine::new(fallback_ctx(), &common::tiny_camera_weights()).unwrap();
    for case in [
        "tiny_camera_agents_1",
        "tiny_camera_agents_2",
        "tiny_camera_agents_3",
        "tiny_camera_resized",
    ] {
        check_camera_case(&mut engine, case, 1e-4);
    }
}

#[test]
fn a_full_size_golden_on_the_portable_profile() {
    let mut engine =
        Engine::load(fallback_ctx(), repo("weights/cobevmoe-opv2v.safetensors")).unwrap();
    check_case(&mut engine, "full_agents_3", Extra { experts: false });
}
