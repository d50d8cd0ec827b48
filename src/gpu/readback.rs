//! What a submission reads back, as a typed plan: each buffer added gets a handle, and the
//! result is read by handle, whatever else was added or left out.

use super::context::GpuContext;
use crate::error::Result;

/// A buffer in a [`ReadPlan`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Handle(usize);

/// The buffers to copy out at the end of a command buffer, into one staging buffer.
#[derive(Default)]
pub struct ReadPlan<'a> {
    parts: Vec<&'a wgpu::Buffer>,
}

impl<'a> ReadPlan<'a> {
    pub fn new() -> Self {
        Self::default()
    }

    /// Read all of `buffer` back.
    pub fn add(&mut self, buffer: &'a wgpu::Buffer) -> Handle {
        self.parts.push(buffer);
        Handle(self.parts.len() - 1)
    }

    /// [`ReadPlan::add`] when `wanted`.
    pub fn add_if(&mut self, wanted: bool, buffer: &'a wgpu::Buffer) -> Option<Handle> {
        wanted.then(|| self.add(buffer))
    }

    /// The staging bytes the plan needs.
    pub fn bytes(&self) -> u64 {
        self.parts.iter().map(|b| b.size()).sum()
    }

    /// Record the copies into `staging` at the end of `encoder`, submit, wait, and map.
    pub fn submit(
        &self,
        ctx: &GpuContext,
        what: &str,
        mut encoder: wgpu::CommandEncoder,
        staging: &wgpu::Buffer,
    ) -> Result<Readback> {
        let pending = self.record(&mut encoder, staging);
        let index = ctx.submit(what, encoder)?;
        ctx.wait(what, &index)?;
        pending.read(ctx, staging, &index)
    }

    /// Record the copies into `staging` at the end of `encoder`: what to read back once the
    /// submission has run ([`PendingRead::read`]). The plan's buffers may be dropped after.
    pub fn record(
        &self,
        encoder: &mut wgpu::CommandEncoder,
        staging: &wgpu::Buffer,
    ) -> PendingRead {
        assert!(
            self.bytes() <= staging.size(),
            "staging sized for every plan"
        );
        let mut offset = 0;
        for b in &self.parts {
            encoder.copy_buffer_to_buffer(b, 0, staging, offset, b.size());
            offset += b.size();
        }
        PendingRead {
            sizes: self.parts.iter().map(|b| b.size()).collect(),
        }
    }
}

/// The layout of a recorded [`ReadPlan`]'s copies in its staging buffer, until they are read.
#[derive(Debug)]
pub struct PendingRead {
    sizes: Vec<u64>,
}

impl PendingRead {
    /// Map `staging` (the buffer given to [`ReadPlan::record`]) once submission `index`,
    /// already waited for, is done.
    pub fn read(
        self,
        ctx: &GpuContext,
        staging: &wgpu::Buffer,
        index: &wgpu::SubmissionIndex,
    ) -> Result<Readback> {
        Ok(Readback {
            parts: ctx.read_submitted_parts(staging, &self.sizes, index)?,
        })
    }
}

/// The bytes a [`ReadPlan`] brought back.
pub struct Readback {
    parts: Vec<Vec<u8>>,
}

impl Readback {
    pub fn bytes(&self, h: Handle) -> &[u8] {
        &self.parts[h.0]
    }

    pub fn f32(&self, h: Handle) -> Vec<f32> {
        bytemuck::pod_collect_to_vec(&self.parts[h.0])
    }
}
