//! A frame as a list of dispatches, built once at load and recorded into one compute pass.

use std::sync::Arc;

use super::context::GpuContext;
use super::shader::{Defines, ShaderSource};
use crate::error::Result;

/// One dispatch: a pipeline, its bindings (fixed at load) and a grid size.
pub struct Step {
    pub label: String,
    /// The shader it runs (`ShaderSource::name`): which kernel variant a profile chose.
    pub kernel: &'static str,
    pipeline: Arc<wgpu::ComputePipeline>,
    /// The pipeline's "recorded into a pass" mark, shared with the context's table.
    recorded: Arc<std::sync::atomic::AtomicBool>,
    bind_group: wgpu::BindGroup,
    workgroups: [u32; 3],
    /// A grid written per frame instead of `workgroups` (three u32s, INDIRECT usage).
    indirect: Option<wgpu::Buffer>,
    /// Dispatches recorded just before this one, as part of it ([`Step::after`]).
    prelude: Vec<Step>,
    /// Floating-point operations of one dispatch (a multiply-add counts two) where the op
    /// wrapper counts them: the arithmetic ops (GEMMs, convs, attention); 0 for data movement
    /// and small elementwise kernels. For benchmarks' GFLOP/s, never for results.
    pub flops: u64,
}

/// A kernel's parameter block (binding 0, `p`): a `#[repr(C)]` struct of 4-byte scalars whose
/// fields are the WGSL `Params` struct's, by name and in order. Declare one with
/// [`kernel_params!`](crate::kernel_params); [`Step::build`] checks it against the shader.
pub trait KernelParams: bytemuck::Pod {
    const FIELDS: &'static [&'static str];
}

/// Declare a kernel's parameter block: the struct and its field list for [`KernelParams`].
/// Fields whose names start with `_` are padding and are not compared with the shader's.
#[macro_export]
macro_rules! kernel_params {
    ($(#[doc = $doc:literal])* $vis:vis struct $name:ident { $($field:ident : $ty:ty),* $(,)? }) => {
        $(#[doc = $doc])*
        #[repr(C)]
        #[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
        $vis struct $name {
            $(pub $field: $ty),*
        }
        impl $crate::gpu::KernelParams for $name {
            const FIELDS: &'static [&'static str] = &[$(stringify!($field)),*];
        }
    };
}

/// What a step binds at one of its bindings: a buffer, or a texel copy (bound as a sampled
/// texture where the shader reads it, as a storage texture where it writes it).
#[derive(Clone, Copy, Debug)]
pub enum Binding<'a> {
    Buffer(&'a wgpu::Buffer),
    Texels(&'a super::texels::Texels),
}

impl<'a> From<&'a wgpu::Buffer> for Binding<'a> {
    fn from(b: &'a wgpu::Buffer) -> Self {
        Binding::Buffer(b)
    }
}

impl<'a> From<&'a super::texels::Texels> for Binding<'a> {
    fn from(t: &'a super::texels::Texels) -> Self {
        Binding::Texels(t)
    }
}

impl<'a> From<&'a Arc<super::texels::Texels>> for Binding<'a> {
    fn from(t: &'a Arc<super::texels::Texels>) -> Self {
        Binding::Texels(t)
    }
}

impl Binding<'_> {
    fn resource(&self) -> wgpu::BindingResource<'_> {
        match self {
            Binding::Buffer(b) => b.as_entire_binding(),
            Binding::Texels(t) => wgpu::BindingResource::TextureView(t.view()),
        }
    }
}

impl Step {
    /// The pipeline it dispatches (for the context to tell which of its pipelines it is).
    pub(crate) fn pipeline(&self) -> &Arc<wgpu::ComputePipeline> {
        &self.pipeline
    }

    /// Build a step from its parameter block and its named bindings: `params` is uploaded and
    /// bound at 0 (`p`), `bindings` at 1, 2, ... Both are checked against the shader: the
    /// parameter fields by name and order, every binding by name, so a misordered or
    /// mismatched binding is an error at load, never a wrong result.
    pub fn build<P: KernelParams>(
        ctx: &GpuContext,
        label: impl Into<String>,
        source: &ShaderSource,
        defines: &Defines,
        params: &P,
        bindings: &[(&str, &wgpu::Buffer)],
        workgroups: [u32; 3],
    ) -> Result<Step> {
        let bound: Vec<(&str, Binding)> = bindings.iter().map(|(n, b)| (*n, (*b).into())).collect();
        Self::build_bound(ctx, label, source, defines, params, &bound, workgroups)
    }

    /// [`Step::build`] with bindings that may be texel copies.
    pub fn build_bound<P: KernelParams>(
        ctx: &GpuContext,
        label: impl Into<String>,
        source: &ShaderSource,
        defines: &Defines,
        params: &P,
        bindings: &[(&str, Binding)],
        workgroups: [u32; 3],
    ) -> Result<Step> {
        let label = label.into();
        let wrong = |why: String| crate::error::Error::Gpu {
            what: format!("building {label} ({})", source.name),
            reason: why,
        };
        // The shader's interface was read once, when its pipeline was compiled.
        let (pipeline, shader, recorded) = ctx.pipeline(source, defines)?;
        let (fields, all) = shader
            .params
            .clone()
            .ok_or_else(|| wrong("the shader has no `struct Params`".into()))?;
        let ours: Vec<&str> = P::FIELDS
            .iter()
            .copied()
            .filter(|f| !f.starts_with('_'))
            .collect();
        if fields != ours || std::mem::size_of::<P>() != 4 * all {
            return Err(wrong(format!(
                "parameters {ours:?} ({} bytes) against the shader's {fields:?} ({all} fields)",
                std::mem::size_of::<P>()
            )));
        }
        let given: Vec<(u32, String)> = std::iter::once((0, "p".to_string()))
            .chain(
                bindings
                    .iter()
                    .enumerate()
                    .map(|(i, (n, _))| (i as u32 + 1, n.to_string())),
            )
            .collect();
        if shader.bindings != given {
            return Err(wrong(format!(
                "bindings {given:?} against the shader's {:?}",
                shader.bindings
            )));
        }
        let uniform = ctx.uniform(&label, params);
        let buffers: Vec<Binding> = std::iter::once(Binding::Buffer(&uniform))
            .chain(bindings.iter().map(|(_, b)| *b))
            .collect();
        Self::new(
            ctx,
            label,
            source.name,
            (pipeline, recorded),
            &buffers,
            workgroups,
        )
    }

    /// A step from positional buffers, bound at group 0 in binding order 0, 1, 2, ... (what
    /// [`Step::build`] makes once it has checked them).
    fn new(
        ctx: &GpuContext,
        label: String,
        kernel: &'static str,
        (pipeline, recorded): (
            Arc<wgpu::ComputePipeline>,
            Arc<std::sync::atomic::AtomicBool>,
        ),
        buffers: &[Binding],
        workgroups: [u32; 3],
    ) -> Result<Step> {
        let layout = pipeline.get_bind_group_layout(0);
        let entries: Vec<wgpu::BindGroupEntry> = buffers
            .iter()
            .enumerate()
            .map(|(i, b)| wgpu::BindGroupEntry {
                binding: i as u32,
                resource: b.resource(),
            })
            .collect();
        let scope = ctx.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let bind_group = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(&label),
            layout: &layout,
            entries: &entries,
        });
        if let Some(e) = pollster::block_on(scope.pop()) {
            // A placeholder for a buffer the adapter cannot hold: that is the fault to name.
            ctx.take_capacity()?;
            return Err(crate::error::Error::Gpu {
                what: format!("binding {label}"),
                reason: e.to_string(),
            });
        }
        let max = ctx.limits.max_compute_workgroups_per_dimension;
        if workgroups.iter().any(|&w| w > max) {
            return Err(crate::error::Error::Gpu {
                what: label,
                reason: format!(
                    "grid {workgroups:?} exceeds the adapter's limit of {max} per dimension"
                ),
            });
        }
        Ok(Step {
            label,
            kernel,
            pipeline,
            recorded,
            bind_group,
            workgroups,
            indirect: None,
            prelude: Vec::new(),
            flops: 0,
        })
    }

    /// Record the dispatch's arithmetic (see [`Step::flops`]).
    pub fn with_flops(mut self, flops: u64) -> Step {
        self.flops = flops;
        self
    }

    /// Record `steps` just before this one, as part of it: the copies of its operands into
    /// their texel copies, which a tuner's trial then times with it.
    pub fn after(mut self, steps: Vec<Step>) -> Step {
        self.prelude.extend(steps);
        self
    }

    /// The dispatches it records: itself and its prelude's.
    pub fn dispatches(&self) -> usize {
        self.parts().len()
    }

    /// Take the grid from `args` at each frame (written there by the frame's uploads, never
    /// larger than the grid this step was built with, so the kernel's bounds still hold).
    pub fn indirect(mut self, args: &wgpu::Buffer) -> Step {
        self.indirect = Some(args.clone());
        self
    }

    /// This step's dispatches as steps, in the order they record: its prelude's, then itself.
    pub fn parts(&self) -> Vec<&Step> {
        let mut parts: Vec<&Step> = self.prelude.iter().flat_map(Step::parts).collect();
        parts.push(self);
        parts
    }

    /// Record the prelude, then this dispatch.
    pub fn record(&self, pass: &mut wgpu::ComputePass<'_>) {
        for step in &self.prelude {
            step.record(pass);
        }
        self.record_alone(pass);
    }

    /// Record this dispatch only (a profile times each of [`Step::parts`] in a pass of its own).
    pub fn record_alone(&self, pass: &mut wgpu::ComputePass<'_>) {
        self.recorded
            .store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(args) = &self.indirect {
            pass.set_pipeline(&self.pipeline);
            pass.set_bind_group(0, &self.bind_group, &[]);
            pass.dispatch_workgroups_indirect(args, 0);
            return;
        }
        if self.workgroups.contains(&0) {
            return;
        }
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, &self.bind_group, &[]);
        pass.dispatch_workgroups(self.workgroups[0], self.workgroups[1], self.workgroups[2]);
    }
}

/// The dispatches of a stage, in order. wgpu inserts the barriers between dependent dispatches
/// of one pass, so a whole frame is one pass and one submission.
#[derive(Default)]
pub struct Schedule {
    pub steps: Vec<Step>,
}

impl Schedule {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn push(&mut self, step: Step) {
        self.steps.push(step);
    }

    pub fn len(&self) -> usize {
        self.steps.len()
    }

    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }

    /// Record into a pass of its own.
    pub fn record(&self, encoder: &mut wgpu::CommandEncoder) {
        let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some("frame"),
            timestamp_writes: None,
        });
        self.record_into(&mut pass);
    }

    /// Record into an open pass, after whatever it already holds.
    pub fn record_into(&self, pass: &mut wgpu::ComputePass<'_>) {
        for step in &self.steps {
            step.record(pass);
        }
    }

    /// Record, submit and wait: for tests of single ops.
    pub fn run(&self, ctx: &GpuContext) -> Result<()> {
        let mut encoder = ctx.device.create_command_encoder(&Default::default());
        self.record(&mut encoder);
        ctx.submit_and_wait("schedule", encoder)
    }
}
