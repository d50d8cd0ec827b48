//! Pictures a person looks at: the BEV segmentation around the ego (ground truth beside it when
//! the scene has some), and the experts' activation maps with their gate and SE weights.

use crate::engine::{Frame, Segmentation};
use crate::error::{Error, Result};
use crate::scene::Scene;
use font8x8::{UnicodeFonts, BASIC_FONTS};

const BACKGROUND: [u8; 3] = [28, 30, 34];
const ROAD: [u8; 3] = [92, 96, 104];
const LANE: [u8; 3] = [236, 200, 64];
const VEHICLE: [u8; 3] = [222, 56, 48];
const GAP: [u8; 3] = [255, 255, 255];

const INK: [u8; 3] = [24, 24, 28];
const EGO: [u8; 3] = [255, 255, 255];
const AGENT: [u8; 3] = [64, 200, 255];
const DROPPED: [u8; 3] = [150, 150, 150];
/// Text is 8 x 8 glyphs (font8x8) drawn at twice their size: 16 pixels a line.
const TEXT_SCALE: usize = 2;
const LINE: usize = 8 * TEXT_SCALE + 6;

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
    fn rect(&mut self, (x0, y0): (usize, usize), (w, h): (usize, usize), c: [u8; 3]) {
        for y in y0..y0 + h {
            for x in x0..x0 + w {
                self.put(x, y, c);
            }
        }
    }
    /// A one-pixel outline of the square of half-side `half` around (cx, cy).
    fn outline(&mut self, (cx, cy): (usize, usize), half: usize, c: [u8; 3]) {
        let (left, top) = (cx.saturating_sub(half), cy.saturating_sub(half));
        for d in 0..=2 * half {
            for (x, y) in [
                (left + d, top),
                (left + d, cy + half),
                (left, top + d),
                (cx + half, top + d),
            ] {
                self.put(x, y, c);
            }
        }
    }
    /// A line from (x0, y0) of `len` pixels towards `(dx, dy)` (a unit vector), 3 pixels wide.
    fn ray(&mut self, (x0, y0): (f64, f64), (dx, dy): (f64, f64), len: f64, c: [u8; 3]) {
        for i in 0..=len as usize {
            let (x, y) = (x0 + dx * i as f64, y0 + dy * i as f64);
            for (ox, oy) in [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)] {
                if x + ox >= 0.0 && y + oy >= 0.0 {
                    self.put((x + ox) as usize, (y + oy) as usize, c);
                }
            }
        }
    }
    /// `s` from (x, y), its top-left corner; returns the width drawn.
    fn text(&mut self, (x, y): (usize, usize), s: &str, c: [u8; 3]) -> usize {
        let k = TEXT_SCALE;
        for (i, ch) in s.chars().enumerate() {
            let glyph = BASIC_FONTS.get(ch).or_else(|| BASIC_FONTS.get('?'));
            for (row, bits) in glyph.unwrap_or([0; 8]).iter().enumerate() {
                for col in 0..8 {
                    if bits & (1 << col) != 0 {
                        self.rect((x + (i * 8 + col) * k, y + row * k), (k, k), c);
                    }
                }
            }
        }
        s.chars().count() * 8 * k
    }
    /// `s` on a dark box, readable over any map.
    fn label(&mut self, (x, y): (usize, usize), s: &str, c: [u8; 3]) {
        let w = s.chars().count() * 8 * TEXT_SCALE;
        self.rect(
            (x.saturating_sub(2), y.saturating_sub(2)),
            (w + 4, 8 * TEXT_SCALE + 4),
            INK,
        );
        self.text((x, y), s, c);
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

/// Where the agents are on a BEV panel: the ego at the centre heading up (row 0 is the front,
/// column 0 the left), every other agent from its agent -> ego transform (x forward, y right).
struct Agents {
    list: Vec<Agent>,
}

/// One agent of the scene but the ego: its index, position (metres forward and right of the
/// ego), heading (a unit vector, forward and right) and whether it got a slot.
struct Agent {
    index: usize,
    at: (f64, f64),
    heading: (f64, f64),
    kept: bool,
}

impl Agents {
    fn of(frame: &Frame, scene: &Scene) -> Self {
        let list = scene
            .transforms()
            .iter()
            .enumerate()
            .skip(1)
            .map(|(i, t)| {
                let (f, r) = (t[(0, 0)], t[(1, 0)]);
                let n = (f * f + r * r).sqrt().max(1e-12);
                Agent {
                    index: i,
                    at: (t[(0, 3)], t[(1, 3)]),
                    heading: (f / n, r / n),
                    kept: frame.kept.contains(&i),
                }
            })
            .collect();
        Agents { list }
    }
}

fn draw_panel(
    img: &mut Image,
    (x0, y0): (usize, usize),
    (size, scale): (usize, usize),
    cells: &[[u8; 3]],
    (agents, metres): (&Agents, f64),
) {
    for y in 0..size * scale {
        for x in 0..size * scale {
            img.put(x0 + x, y0 + y, cells[(y / scale) * size + x / scale]);
        }
    }
    let side = size * scale;
    let px_per_m = side as f64 / metres;
    let (cx, cy) = ((x0 + side / 2) as f64, (y0 + side / 2) as f64);
    // Other agents first, so the ego's mark stays on top; headings as rays of 4 m.
    for a in &agents.list {
        let (i, (fwd, right), (hf, hr), kept) = (a.index, a.at, a.heading, a.kept);
        let (x, y) = (cx + right * px_per_m, cy - fwd * px_per_m);
        let inside =
            x >= x0 as f64 && x < (x0 + side) as f64 && y >= y0 as f64 && y < (y0 + side) as f64;
        if !inside {
            continue;
        }
        let c = if kept { AGENT } else { DROPPED };
        img.outline((x as usize, y as usize), 2 * scale, c);
        img.ray((x, y), (hr, -hf), 4.0 * px_per_m, c);
        let tag = if kept {
            format!("{i}")
        } else {
            format!("{i} dropped")
        };
        img.label((x as usize + 3 * scale, y as usize + 3 * scale), &tag, c);
    }
    img.outline((cx as usize, cy as usize), 4 * scale, EGO);
    img.ray((cx, cy), (0.0, -1.0), 6.0 * px_per_m, EGO);
    img.label(
        (cx as usize + 5 * scale, cy as usize + 4 * scale),
        "ego",
        EGO,
    );
}

/// The ego's camera images in a 2-column grid filling a `side` x `side` panel (nearest sampling,
/// aspect kept), each named by its index in the scene, for camera scenes.
fn draw_cameras(img: &mut Image, (x0, y0): (usize, usize), side: usize, scene: &Scene) {
    let Some(c) = &scene.cameras else { return };
    let [_, m, h, w] = c.shape;
    let cols = 2.min(m).max(1);
    let rows = m.div_ceil(cols);
    let cell = (side / cols).min(side / rows);
    let scale = (h.max(w) as f64 / cell as f64).max(1e-9);
    for k in 0..m {
        let (cx, cy) = (x0 + (k % cols) * cell, y0 + (k / cols) * cell);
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
        img.label((cx + 4, cy + 4), &format!("camera {k}"), EGO);
    }
}

/// The segmentation picture, each panel named above it: the ego's camera images for a camera
/// scene, the prediction, then the ground truth when the scene has it; on the maps the ego (the
/// centre, heading up), the other agents with their headings (dropped ones in grey); below, the
/// legend, a scale bar, and why each dropped agent was dropped. `metres` is the maps' side.
pub fn segmentation_png(frame: &Frame, scene: &Scene, metres: f64) -> Result<Vec<u8>> {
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
    let mut panels = vec![("prediction", colours(size, head("dynamic"), head("static")))];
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
        panels.push(("ground truth", colours(size, gt_d, gt_s)));
    }
    let side = size * scale;
    let first = usize::from(scene.cameras.is_some());
    let columns = first + panels.len();
    let width = columns * (side + 8) - 8;
    // The footer: the legend (wrapped to the picture's width), a scale bar of 20 m, and why
    // each dropped agent was dropped (wrapped).
    let legend = [
        ("background", BACKGROUND),
        ("road", ROAD),
        ("lane", LANE),
        ("vehicle", VEHICLE),
        ("ego", EGO),
        ("other agents", AGENT),
        ("dropped", DROPPED),
    ];
    let glyph = 8 * TEXT_SCALE;
    let mut placed = Vec::new();
    let (mut x, mut row) = (0, 0);
    for (name, c) in legend {
        let w = 22 + name.len() * glyph + 24;
        if x > 0 && x + w > width {
            (x, row) = (0, row + 1);
        }
        placed.push((x, row, name, c));
        x += w;
    }
    let notes = footer_notes(
        frame,
        format!("each map {metres:.0} m a side, the ego at its centre heading up"),
        width / glyph,
    );
    let top = LINE;
    let footer = (row + 1) * LINE + notes.len() * LINE + 10;
    let mut img = Image::new(width, top + side + footer, GAP);
    if first == 1 {
        img.text((0, 3), "the ego's cameras", INK);
        draw_cameras(&mut img, (0, top), side, scene);
    }
    let agents = Agents::of(frame, scene);
    for (i, (name, cells)) in panels.iter().enumerate() {
        let x0 = (first + i) * (side + 8);
        img.text((x0, 3), name, INK);
        draw_panel(&mut img, (x0, top), (size, scale), cells, (&agents, metres));
    }
    let y0 = top + side + 6;
    for (x, r, name, c) in placed {
        let y = y0 + r * LINE;
        img.rect((x, y), (16, 16), c);
        img.outline((x + 8, y + 8), 8, INK);
        img.text((x + 22, y), name, INK);
    }
    let y = y0 + (row + 1) * LINE;
    let bar = (20.0 * side as f64 / metres).round() as usize;
    img.rect((0, y + 4), (bar, 8), INK);
    for (k, line) in notes.iter().enumerate() {
        // The first note sits beside the scale bar.
        let x = if k == 0 { bar + 10 } else { 0 };
        img.text((x, y + k * LINE), line, INK);
    }
    img.png()
}
/// A picture's notes under its legend: the scale bar's "20 m", what the picture shows, and why
/// each dropped agent was dropped, wrapped to `chars` characters.
fn footer_notes(frame: &Frame, what: String, chars: usize) -> Vec<String> {
    ["20 m".to_string(), what]
        .into_iter()
        .chain(
            frame
                .dropped
                .iter()
                .map(|(i, why)| format!("agent {i} dropped: {why}")),
        )
        .flat_map(|t| wrap(&t, chars))
        .collect()
}

/// `text` in lines of at most `chars` characters, broken at spaces where it can be.
fn wrap(text: &str, chars: usize) -> Vec<String> {
    let chars = chars.max(8);
    let mut lines = vec![String::new()];
    for word in text.split(' ') {
        let line = lines.last_mut().expect("one line at least");
        if !line.is_empty() && line.chars().count() + 1 + word.chars().count() > chars {
            lines.push(String::new());
        }
        let line = lines.last_mut().expect("one line at least");
        if !line.is_empty() {
            line.push(' ');
        }
        line.push_str(word);
    }
    lines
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

/// The experts of the slots with agents, each column named by its slot: each one's activation
/// map (mean over channels, one shared colour scale, drawn below with its range) over two
/// labelled bars, its gate weight (blue) and the FusionModule's SE weight of its slot's map
/// (orange); a last column holds F_res's SE weight.
pub fn diagnostics_png(frame: &Frame, height: usize, width: usize) -> Result<Vec<u8>> {
    let (Some(d), Some(gate), Some(se)) = (&frame.diagnostics, &frame.gate, &frame.se_weights)
    else {
        return Err(Error::Input("the frame has no diagnostics to draw".into()));
    };
    let k = d.activation.len() / (height * width);
    let scale = (256 / height.max(width)).max(1);
    let (pw, ph, bar) = (width * scale, height * scale, 16);
    let peak = d.activation.iter().fold(1e-12f32, |m, v| m.max(v.abs()));
    let top = LINE;
    // Below the maps: the colour scale, then per bar a label line and the bar.
    let scale_y = top + ph + 6;
    let bars_y = scale_y + 12 + LINE + 4;
    let mut img = Image::new((k + 1) * (pw + 8), bars_y + 2 * (LINE + bar + 6), GAP);
    let bar_at = |img: &mut Image, x0: usize, y0: usize, label: &str, value: f32, colour| {
        img.text((x0, y0), label, INK);
        let len = (value.clamp(0.0, 1.0) * pw as f32).round() as usize;
        for y in y0 + LINE..y0 + LINE + bar {
            for x in 0..pw {
                img.put(x0 + x, y, if x < len { colour } else { [220, 220, 220] });
            }
        }
    };
    // The kept agents fill the first slots, so expert e is slot e's.
    for (e, map) in d.activation.chunks(height * width).enumerate() {
        let x0 = e * (pw + 8);
        let who = if e == 0 {
            "ego".to_string()
        } else {
            format!("agent {}", frame.kept.get(e).copied().unwrap_or(e))
        };
        img.text((x0, 3), &format!("slot {e}: {who}"), INK);
        for y in 0..ph {
            for x in 0..pw {
                img.put(
                    x0 + x,
                    top + y,
                    diverging(map[(y / scale) * width + x / scale] / peak),
                );
            }
        }
        bar_at(
            &mut img,
            x0,
            bars_y,
            &format!("gate {:.3}", gate[e]),
            gate[e],
            [40, 120, 220],
        );
        let y = bars_y + LINE + bar + 6;
        bar_at(
            &mut img,
            x0,
            y,
            &format!("SE {:.3}", se[e]),
            se[e],
            [230, 140, 30],
        );
    }
    let x0 = k * (pw + 8);
    img.text((x0, 3), "F_res", INK);
    // F_res is no expert's map (the fused map plus the weighted experts): say so, not a blank.
    img.text((x0, top + ph / 2 - LINE), "not an expert:", INK);
    img.text((x0, top + ph / 2), "F_c + w F_moe", INK);
    let y = bars_y + LINE + bar + 6;
    let last = se[se.len() - 1];
    bar_at(
        &mut img,
        x0,
        y,
        &format!("SE {last:.3}"),
        last,
        [230, 140, 30],
    );
    // The colour scale of every map: -peak (blue) .. 0 (white) .. +peak (red).
    for x in 0..pw {
        let t = 2.0 * x as f32 / (pw - 1).max(1) as f32 - 1.0;
        for y in scale_y..scale_y + 12 {
            img.put(x, y, diverging(t));
        }
    }
    img.text((0, scale_y + 14), &format!("-{peak:.3}"), INK);
    let plus = format!("+{peak:.3}");
    img.text((pw - plus.len() * 8 * TEXT_SCALE, scale_y + 14), &plus, INK);
    img.text(
        (pw + 12, scale_y + 2),
        "mean over channels of each expert's map",
        INK,
    );
    img.png()
}

const POINT_EGO: [u8; 3] = [120, 190, 255];
const POINT_OTHER: [u8; 3] = [255, 170, 80];
const PREDICTED: [u8; 3] = [80, 230, 120];
const TRUTH: [u8; 3] = [235, 70, 70];

impl Image {
    /// A one-pixel line between two points (clipped to the picture).
    fn line(&mut self, (x0, y0): (f64, f64), (x1, y1): (f64, f64), c: [u8; 3]) {
        let n = (x1 - x0).abs().max((y1 - y0).abs()).ceil().max(1.0) as usize;
        for i in 0..=n {
            let t = i as f64 / n as f64;
            let (x, y) = (x0 + (x1 - x0) * t, y0 + (y1 - y0) * t);
            if x >= 0.0 && y >= 0.0 {
                self.put(x as usize, y as usize, c);
            }
        }
    }
}

/// A LiDAR frame from above: every kept agent's points in the ego's frame (the ego's blue, the
/// others' orange), the predicted boxes (green, a tick at the front) and the truth boxes (red),
/// over the model's range, x (forward) to the right, y (left) up; a legend and a scale bar.
pub fn detection_png(frame: &Frame, scene: &Scene, range: [f64; 6]) -> Result<Vec<u8>> {
    let (Some(det), Some(points)) = (&frame.detections, &scene.points) else {
        return Err(Error::Input("the frame has no detections to draw".into()));
    };
    let (xw, yw) = (range[3] - range[0], range[4] - range[1]);
    let scale = (1200.0 / xw).min(800.0 / yw).max(1.0); // pixels per metre
    let (pw, ph) = ((xw * scale).round() as usize, (yw * scale).round() as usize);
    let to_px = |x: f64, y: f64| ((x - range[0]) * scale, (range[4] - y) * scale);
    let legend = [
        ("ego's points", POINT_EGO),
        ("collaborators' points", POINT_OTHER),
        ("predicted boxes", PREDICTED),
        ("truth boxes", TRUTH),
    ];
    let glyph = 8 * TEXT_SCALE;
    let notes = footer_notes(
        frame,
        format!(
            "{} detections; the ego at the centre heading right; {:.0} x {:.0} m",
            det.boxes.len(),
            xw,
            yw
        ),
        pw / glyph,
    );
    let top = LINE;
    let footer = 2 * LINE + notes.len() * LINE + 10;
    let mut img = Image::new(pw, top + ph + footer, GAP);
    img.text((0, 3), "prediction and truth, from above", INK);
    img.rect((0, top), (pw, ph), BACKGROUND);
    let transforms = scene.transforms();
    for (slot, &i) in frame.kept.iter().enumerate() {
        let t = &transforms[i];
        let c = if slot == 0 { POINT_EGO } else { POINT_OTHER };
        for p in points.agent(i).chunks_exact(4) {
            let (x, y) = (p[0] as f64, p[1] as f64);
            let (ex, ey) = (
                t[(0, 0)] * x + t[(0, 1)] * y + t[(0, 3)],
                t[(1, 0)] * x + t[(1, 1)] * y + t[(1, 3)],
            );
            let (px, py) = to_px(ex, ey);
            if px >= 0.0 && py >= 0.0 && (px as usize) < pw && (py as usize) < ph {
                img.put(px as usize, top + py as usize, c);
            }
        }
    }
    let draw = |img: &mut Image, b: &crate::detection::Box7, c: [u8; 3], tick: bool| {
        let f = crate::detection::footprint(b);
        for k in 0..4 {
            let (a, z) = (f[k], f[(k + 1) % 4]);
            let (ax, ay) = to_px(a[0], a[1]);
            let (zx, zy) = to_px(z[0], z[1]);
            img.line((ax, top as f64 + ay), (zx, top as f64 + zy), c);
        }
        if tick {
            // corners 0 and 1 are the front
            let (cx, cy) = to_px(b[0] as f64, b[1] as f64);
            let (fx, fy) = to_px((f[0][0] + f[1][0]) / 2.0, (f[0][1] + f[1][1]) / 2.0);
            img.line((cx, top as f64 + cy), (fx, top as f64 + fy), c);
        }
    };
    for b in scene.gt_boxes.iter().flatten() {
        draw(&mut img, b, TRUTH, false);
    }
    for b in &det.boxes {
        draw(&mut img, b, PREDICTED, true);
    }
    let (ex, ey) = to_px(0.0, 0.0);
    img.outline((ex as usize, top + ey as usize), 3, EGO);
    let y0 = top + ph + 6;
    let mut x = 0;
    for (name, c) in legend {
        img.rect((x, y0), (16, 16), c);
        img.text((x + 22, y0), name, INK);
        x += 22 + name.len() * glyph + 24;
    }
    let y = y0 + LINE + 4;
    let bar = (20.0 * scale).round() as usize;
    img.rect((0, y + 4), (bar, 8), INK);
    for (k, line) in notes.iter().enumerate() {
        let x = if k == 0 { bar + 10 } else { 0 };
        img.text((x, y + k * LINE), line, INK);
    }
    img.png()
}

#[cfg(test)]
mod tests {
    #[test]
    fn text_wraps_at_spaces_within_the_width() {
        let lines = super::wrap(
            "agent 3 dropped: 95.000 m away, beyond the range of 70 m",
            20,
        );
        assert!(lines.iter().all(|l| l.chars().count() <= 20), "{lines:?}");
        assert_eq!(
            lines.join(" "),
            "agent 3 dropped: 95.000 m away, beyond the range of 70 m"
        );
        assert_eq!(super::wrap("short", 20), vec!["short"]);
    }

    #[test]
    fn every_character_of_the_labels_has_a_glyph() {
        use font8x8::UnicodeFonts;
        for ch in "the ego's cameras prediction ground truth 0123456789.:;,-+_() m".chars() {
            assert!(super::BASIC_FONTS.get(ch).is_some(), "{ch:?}");
        }
    }
}
