//! The camera encoder (docs/numerics.md section 7, CoBEVT's SinBEVT): each agent's camera images to its
//! BEV map. `resnet` is the image backbone (ResNet34, `encoder.encoder.*`), `fax` the
//! cross-view transformer (`fax.*`). [`EncoderGpu`] runs both for one agent at a time and
//! records several agents into one submission: per agent, its inputs are copied from a slot of
//! the frame's upload buffers into the encoder's, the passes run, and the map is copied out.

pub mod fax;
pub mod resnet;

use crate::error::{Error, Result};
use crate::gpu::{GpuContext, Schedule, Step, Tensor};
use crate::model::stage::{pass_stamps, FrameSpec, Stage, Stamps};
use crate::model::Weights;
use crate::ops::image::{image_prep, pack_bytes};
use crate::scene::Cameras;

use fax::{FaxGpu, FaxWeights};
use resnet::{ResnetGpu, ResnetWeights};

/// The encoder's weights, read and checked on the host.
pub struct EncoderWeights {
    pub resnet: ResnetWeights,
    pub fax: FaxWeights,
    /// The model's image size (height, width).
    pub image: (usize, usize),
}

impl EncoderWeights {
    /// `None` for a model without a camera encoder.
    pub fn load(w: &Weights) -> Result<Option<Self>> {
        let Some(enc) = &w.config.encoder else {
            return Ok(None);
        };
        Ok(Some(EncoderWeights {
            resnet: ResnetWeights::load(w)?,
            fax: FaxWeights::load(w)?,
            image: (enc.image_height, enc.image_width),
        }))
    }

    /// The BEV map's size: [C, H, W].
    pub fn output_shape(&self) -> [usize; 3] {
        let cfg = &self.fax.config;
        let (h, w) = cfg.bev_size(cfg.levels() - 1);
        [cfg.dim[0], h, w]
    }
}

/// The encoder on the GPU for agents of `cams` cameras with images of `source` size, with
/// upload slots for up to `capacity` agents a frame.
pub struct EncoderGpu {
    pub cams: usize,
    pub source: (usize, usize),
    pub capacity: usize,
    /// Every slot's packed image bytes, and the one agent's the preparation reads.
    uploads: wgpu::Buffer,
    images: Tensor,
    slot_bytes: u64,
    /// Per FAX level: every slot's rays and camera-centre embeddings.
    rays: Vec<(wgpu::Buffer, u64)>,
    centres: Vec<(wgpu::Buffer, u64)>,
    /// Image preparation and ResNet; FAX's steps follow in the same pass.
    schedule: Schedule,
    fax: FaxGpu,
    map_bytes: u64,
    /// Where each agent's map goes: slot `i` at `i * map_bytes` (the fusion's slot maps).
    out: wgpu::Buffer,
}

impl EncoderGpu {
    pub fn new(
        ctx: &GpuContext,
        w: &EncoderWeights,
        cams: usize,
        source: (usize, usize),
        capacity: usize,
        out: &wgpu::Buffer,
    ) -> Result<Self> {
        let words = (cams * source.0 * source.1 * 3).div_ceil(4);
        let slot_bytes = (words * 4) as u64;
        let limit = ctx.max_buffer_bytes();
        if slot_bytes * capacity as u64 > limit {
            return Err(Error::Capacity(format!(
                "{cams} camera images of {} x {} per agent need {} MiB for {capacity} agents; this adapter's buffers hold at most {} MiB",
                source.0,
                source.1,
                (slot_bytes * capacity as u64) >> 20,
                limit >> 20
            )));
        }
        let uploads = ctx.storage("encoder.uploads", slot_bytes * capacity as u64);
        let images = ctx.tensor("encoder.images", &[words]);
        let resnet = ResnetGpu::new(ctx, &w.resnet, cams, w.image)?;
        let fax = FaxGpu::new(ctx, &w.fax, cams, &resnet.features)?;
        let mut schedule = Schedule::new();
        schedule.push(image_prep(
            ctx,
            "encoder.image_prep",
            (cams, source),
            w.image,
            &images,
            &resnet.input,
        )?);
        for s in resnet.schedule.steps {
            schedule.push(s);
        }
        let (mut rays, mut centres) = (Vec::new(), Vec::new());
        for (i, &(_, (h, wd))) in w.fax.levels_in.iter().enumerate() {
            let r = (cams * h * wd * 4 * 4) as u64;
            let c = (cams * w.fax.centre_width(i) * 4) as u64;
            rays.push((
                ctx.storage(&format!("encoder.rays{i}"), r * capacity as u64),
                r,
            ));
            centres.push((
                ctx.storage(&format!("encoder.centres{i}"), c * capacity as u64),
                c,
            ));
        }
        let [c, h, wd] = w.output_shape();
        Ok(EncoderGpu {
            cams,
            source,
            capacity,
            uploads,
            images,
            slot_bytes,
            rays,
            centres,
            schedule,
            fax,
            map_bytes: (c * h * wd * 4) as u64,
            out: out.clone(),
        })
    }

    /// Write agent `agent` of `cameras` into upload slot `slot` (images and camera geometry).
    pub fn write(
        &self,
        ctx: &GpuContext,
        w: &EncoderWeights,
        cameras: &Cameras,
        agent: usize,
        slot: usize,
    ) -> Result<()> {
        let [_, m, h, wd] = cameras.shape;
        if m != self.cams || (h, wd) != self.source || slot >= self.capacity {
            return Err(Error::Scene(format!(
                "camera input of {m} images of {h} x {wd} in slot {slot}: the encoder was built for {} of {:?} and {} slots",
                self.cams, self.source, self.capacity
            )));
        }
        let per = m * h * wd * 3;
        let bytes = pack_bytes(&cameras.images[agent * per..(agent + 1) * per]);
        ctx.queue.write_buffer(
            &self.uploads,
            slot as u64 * self.slot_bytes,
            bytemuck::cast_slice(&bytes),
        );
        let cams = agent * m..(agent + 1) * m;
        let geometry = self.fax.geometry(
            &w.fax,
            &cameras.intrinsics[cams.clone()],
            &cameras.extrinsics[cams],
        )?;
        for (i, (rays, centres)) in geometry.iter().enumerate() {
            ctx.queue.write_buffer(
                &self.rays[i].0,
                slot as u64 * self.rays[i].1,
                bytemuck::cast_slice(rays),
            );
            ctx.queue.write_buffer(
                &self.centres[i].0,
                slot as u64 * self.centres[i].1,
                bytemuck::cast_slice(centres),
            );
        }
        Ok(())
    }

    /// Copy slot `slot`'s inputs from the upload buffers into the encoder's.
    fn copy_in(&self, encoder: &mut wgpu::CommandEncoder, slot: u64) {
        encoder.copy_buffer_to_buffer(
            &self.uploads,
            slot * self.slot_bytes,
            self.images.buffer(),
            0,
            self.slot_bytes,
        );
        for (i, (all, n)) in self.rays.iter().enumerate() {
            encoder.copy_buffer_to_buffer(all, slot * n, self.fax.rays(i), 0, *n);
        }
        for (i, (all, n)) in self.centres.iter().enumerate() {
            encoder.copy_buffer_to_buffer(all, slot * n, self.fax.centres(i), 0, *n);
        }
    }

    /// One agent's dispatches: image preparation, ResNet, FAX.
    fn agent_steps(&self) -> impl Iterator<Item = &Step> {
        self.schedule.steps.iter().chain(&self.fax.schedule.steps)
    }

    pub fn map_bytes(&self) -> u64 {
        self.map_bytes
    }
}

/// Per agent of the frame (upload slots `0..used`): its inputs copied in, one pass, its map
/// copied to `out` at `slot * map bytes` (the fusion's slot maps).
impl Stage for EncoderGpu {
    fn name(&self) -> &'static str {
        "encoder"
    }

    fn runs(&self, frame: &FrameSpec) -> bool {
        frame.camera
    }

    fn steps(&self, frame: &FrameSpec) -> Vec<&Step> {
        (0..frame.used).flat_map(|_| self.agent_steps()).collect()
    }

    fn record(
        &self,
        encoder: &mut wgpu::CommandEncoder,
        frame: &FrameSpec,
        stamps: Option<Stamps<'_>>,
    ) {
        for slot in 0..frame.used {
            self.copy_in(encoder, slot as u64);
            {
                let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some("encoder"),
                    timestamp_writes: pass_stamps(stamps, slot, frame.used),
                });
                for step in self.agent_steps() {
                    step.record(&mut pass);
                }
            }
            encoder.copy_buffer_to_buffer(
                &self.fax.output,
                0,
                &self.out,
                slot as u64 * self.map_bytes,
                self.map_bytes,
            );
        }
    }

    fn record_inputs(&self, encoder: &mut wgpu::CommandEncoder, _frame: &FrameSpec) {
        // The profile times one agent's dispatches on the first slot's inputs.
        self.copy_in(encoder, 0);
    }
}
