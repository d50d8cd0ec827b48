//! Everything that talks to wgpu: adapter choice, the pipeline cache, buffers and the frame schedule.

pub mod compile_ahead;
mod context;
mod readback;
mod schedule;
mod shader;
mod tensor;
mod texels;
mod timer;
pub mod tuning;

pub use context::{
    parse_wait_limit, wait_limit_from_env, AdapterChoice, ContextOptions, GpuContext, Profile,
    ADAPTER_ENV, WAIT_LIMIT_ENV,
};
pub use readback::{Handle, PendingRead, ReadPlan, Readback};
pub use schedule::{Binding, KernelParams, Schedule, Step};
pub use shader::{
    shader_binding_kinds, shader_bindings, shader_params, BindingKind, Defines, ShaderInterface,
    ShaderSource,
};
pub use tensor::{Layout, Tensor};
pub use texels::{TexelFormat, Texels, TEXEL_ROW, TEXEL_ROW_SHIFT};
pub use timer::StageTimer;
pub use tuning::{TuneMode, Tuner, TuningOptions};
