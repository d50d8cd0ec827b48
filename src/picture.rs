//! Pictures a person looks at: the BEV segmentation around the ego (ground truth beside it when
//! the scene has some), and the experts' activation maps with their gate and SE weights.

use crate::engine::{Frame, Segmentation};
use crate::error::{Error, Result};
use crate::scene::Scene;

const BACKGROUND: [u8; 3] = [28, 30, 34];
const ROAD: [u8; 3] = [92, 96, 104];
const LANE: [u8; 3] = [236, 200, 64];
const VEHICLE: [u8; 3] = [222, 56, 48];
const GAP: [u8; 3] = [255, 255, 255];

struct Image {
    width: usize,
    height: usize,
    rgb: Vec<u8>,
}

impl Image {
    fn new(width: usize, height: usize, fill: [u8; 3]) -> Self {
        Image {
            width,
            height,
            rgb: fill.repeat(width * height),
        }
    }
    fn put(&mut self, x: usize, y: usize, c: [u8; 3]) {
        if x < self.width && y < self.height {
            let i = 3 * (y * self.width + x);
            self.rgb[i..i + 3].copy_from_slice(&c);
        }
    }
    fn png(&self) -> Result<Vec<u8>> {
        let mut out = Vec::new();
        let mut enc = png::Encoder::new(&mut out, self.width as u32, self.height as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let fail = |e: png::EncodingError| Error::Output(format!("encoding a PNG: {e}"));
        let mut w = enc.write_header().map_err(fail)?;
        w.write_image_data(&self.rgb).map_err(fail)?;
        w.finish().map_err(fail)?;
        Ok(out)
    }
}

/// Colour per cell: the static classes as the ground, vehicles on top.
fn colours(size: usize, dynamic: Option<&[u8]>, statics: Option<&[u8]>) -> Vec<[u8; 3]> {
    (0..size * size)
        .map(|i| {
            if dynamic.is_some_and(|d| d[i] == 1) {
                return VEHICLE;
            }
            match statics.map(|s| s[i]) {
                Some(1) => ROAD,
                Some(2) => LANE,
                _ => BACKGROUND,
            }
        })
        .collect()
}

fn draw_panel(img: &mut Image, x0: usize, size: usize, scale: usize, cells: &[[u8; 3]]) {
    for y in 0..size * scale {
        for x in 0..size * scale {
            img.put(x0 + x, y, cells[(y / scale) * size + x / scale]);
        }
    }
    // The ego sits at the centre of its own BEV map: outline it.
    let (c, r) = (x0 + size * scale / 2, size * scale / 2);
    let half = 4 * scale;
    let (left, top) = (c.saturating_sub(half), r.saturating_sub(half));
    for d in 0..=2 * half {
        for (x, y) in [
            (left + d, top),
            (left + d, r + half),
            (left, top + d),
            (c + half, top + d),
        ] {
            img.put(x, y, GAP);
        }
    }
}

/// The ego's camera images in a 2-column grid filling a `side` x `side` panel (nearest sampling,
/// aspect kept), for camera scenes.
fn draw_cameras(img: &mut Image, x0: usize, side: usize, scene: &Scene) {
    let Some(c) = &scene.cameras else { return };
    let [_, m, h, w] = c.shape;
    let cols = 2.min(m).max(1);
    let rows = m.div_ceil(cols);
    let cell = (side / cols).min(side / rows);
    let scale = (h.max(w) as f64 / cell as f64).max(1e-9);
    for k in 0..m {
        let (cx, cy) = (x0 + (k % cols) * cell, (k / cols) * cell);
        let (th, tw) = ((h as f64 / scale) as usize, (w as f64 / scale) as usize);
        for y in 0..th.saturating_sub(2) {
            for x in 0..tw.saturating_sub(2) {
                let (sy, sx) = (
                    ((y as f64 * scale) as usize).min(h - 1),
                    ((x as f64 * scale) as usize).min(w - 1),
                );
                let i = ((k * h + sy) * w + sx) * 3;
                img.put(
                    cx + x,
                    cy + y,
                    [c.images[i], c.images[i + 1], c.images[i + 2]],
                );
            }
        }
    }
}

/// The segmentation picture: the ego's camera images for a camera scene, the prediction, then
/// the ground truth when the scene has it.
pub fn segmentation_png(frame: &Frame, scene: &Scene) -> Result<Vec<u8>> {
    let head = |name: &str| {
        frame
            .segmentation
            .iter()
            .find(|s| s.name == name)
            .map(|s: &Segmentation| &s.map[..])
    };
    let size = frame.segmentation.first().map_or(0, |s| s.size);
    if size == 0 {
        return Err(Error::Input("the frame has no segmentation to draw".into()));
    }
    let scale = (512 / size).max(1);
    let mut panels = vec![colours(size, head("dynamic"), head("static"))];
    let gt_d = scene
        .gt_dynamic
        .as_ref()
        .filter(|g| g.size == [size, size])
        .map(|g| &g.classes[..]);
    let gt_s = scene
        .gt_static
        .as_ref()
        .filter(|g| g.size == [size, size])
        .map(|g| &g.classes[..]);
    if gt_d.is_some() || gt_s.is_some() {
        panels.push(colours(size, gt_d, gt_s));
    }
    let side = size * scale;
    let first = usize::from(scene.cameras.is_some());
    let mut img = Image::new((first + panels.len()) * (side + 8) - 8, side, GAP);
    draw_cameras(&mut img, 0, side, scene);
    for (i, p) in panels.iter().enumerate() {
        draw_panel(&mut img, (first + i) * (side + 8), size, scale, p);
    }
    img.png()
}

/// Diverging blue-white-red for t in [-1, 1].
fn diverging(t: f32) -> [u8; 3] {
    let t = t.clamp(-1.0, 1.0);
    let (full, fade) = (255.0, 255.0 * (1.0 - t.abs()));
    if t >= 0.0 {
        [full as u8, fade as u8, fade as u8]
    } else {
        [fade as u8, fade as u8, full as u8]
    }
}

/// The experts of the slots with agents: each one's activation map (mean over channels, one
/// shared colour scale) over two bars, its gate weight (blue) and the FusionModule's SE weight
/// of its slot's map (orange); a last column holds F_res's SE weight.
pub fn diagnostics_png(frame: &Frame, height: usize, width: usize) -> Result<Vec<u8>> {
    let (Some(d), Some(gate), Some(se)) = (&frame.diagnostics, &frame.gate, &frame.se_weights)
    else {
        return Err(Error::Input("the frame has no diagnostics to draw".into()));
    };
    let k = d.activation.len() / (height * width);
    let scale = (256 / height.max(width)).max(1);
    let (pw, ph, bar) = (width * scale, height * scale, 16);
    let peak = d.activation.iter().fold(1e-12f32, |m, v| m.max(v.abs()));
    let mut img = Image::new((k + 1) * (pw + 8), ph + 2 * (bar + 8), GAP);
    let bar_at = |img: &mut Image, x0: usize, y0: usize, value: f32, colour: [u8; 3]| {
        let len = (value.clamp(0.0, 1.0) * pw as f32).round() as usize;
        for y in y0..y0 + bar {
            for x in 0..pw {
                img.put(x0 + x, y, if x < len { colour } else { [220, 220, 220] });
            }
        }
    };
    // The kept agents fill the first slots, so expert e is slot e's.
    for (e, map) in d.activation.chunks(height * width).enumerate() {
        let x0 = e * (pw + 8);
        for y in 0..ph {
            for x in 0..pw {
                img.put(
                    x0 + x,
                    y,
                    diverging(map[(y / scale) * width + x / scale] / peak),
                );
            }
        }
        bar_at(&mut img, x0, ph + 8, gate[e], [40, 120, 220]);
        bar_at(&mut img, x0, ph + bar + 16, se[e], [230, 140, 30]);
    }
    let x0 = k * (pw + 8);
    bar_at(
        &mut img,
        x0,
        ph + bar + 16,
        se[se.len() - 1],
        [230, 140, 30],
    );
    img.png()
}
