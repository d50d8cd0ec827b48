//! GPU timestamps around the stages of a frame, where the adapter has TIMESTAMP_QUERY.
//! Each stage is its own compute pass (still one submission) with a begin and an end stamp.

use super::context::GpuContext;

pub struct StageTimer {
    pub set: wgpu::QuerySet,
    /// Resolved stamps, copied out with the frame's other readbacks.
    pub resolved: wgpu::Buffer,
    stages: u32,
    period_ns: f64,
}

impl StageTimer {
    /// `None` where the adapter has no timestamps.
    pub fn new(ctx: &GpuContext, stages: usize) -> Option<Self> {
        if !ctx.has_timestamps() {
            return None;
        }
        let count = 2 * stages as u32;
        let set = ctx.device.create_query_set(&wgpu::QuerySetDescriptor {
            label: Some("stage timestamps"),
            ty: wgpu::QueryType::Timestamp,
            count,
        });
        let resolved = ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("stage timestamps resolved"),
            size: count as u64 * 8,
            usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        Some(StageTimer {
            set,
            resolved,
            stages: stages as u32,
            period_ns: ctx.queue.get_timestamp_period() as f64,
        })
    }

    pub fn writes(&self, stage: usize) -> wgpu::ComputePassTimestampWrites<'_> {
        wgpu::ComputePassTimestampWrites {
            query_set: &self.set,
            beginning_of_pass_write_index: Some(2 * stage as u32),
            end_of_pass_write_index: Some(2 * stage as u32 + 1),
        }
    }

    /// Record the resolve of the first `stages` stages' stamps after their passes (a frame
    /// may run fewer stages than the timer holds; only written stamps are resolved).
    pub fn resolve(&self, encoder: &mut wgpu::CommandEncoder, stages: usize) {
        let n = 2 * (stages as u32).min(self.stages);
        encoder.resolve_query_set(&self.set, 0..n, &self.resolved, 0);
    }

    /// Milliseconds of each of the first `stages` stages, from the resolved bytes.
    pub fn millis(&self, bytes: &[u8], stages: usize) -> Vec<f64> {
        let mut ticks: Vec<u64> = bytemuck::pod_collect_to_vec(bytes);
        ticks.truncate(2 * stages.min(self.stages as usize));
        ticks
            .chunks(2)
            .map(|t| t[1].saturating_sub(t[0]) as f64 * self.period_ns / 1e6)
            .collect()
    }
}
