//! Rendering: every env draws itself into a [`Frame`] (a pixel canvas with a world-coordinate
//! view, drawn with `tiny-skia`); frames are saved as PNG or joined into an animated GIF.

use std::path::Path;

use tiny_skia::{Color, FillRule, Paint, PathBuilder, Pixmap, Stroke, Transform};

/// An RGB colour.
pub type Rgb = [u8; 3];

/// Why a frame or animation could not be written.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    /// Encoding failed.
    #[error("encoding {what}: {detail}")]
    Encode {
        /// `png` or `gif`.
        what: &'static str,
        /// The encoder's message.
        detail: String,
    },
    /// Writing the file failed.
    // The I/O error is part of the message, not a `source`: an error chain would print it twice.
    #[error("writing {path}: {error}")]
    Io {
        /// The file.
        path: String,
        /// The error.
        error: std::io::Error,
    },
}

/// A canvas of `width × height` pixels showing the world rectangle set by [`Frame::view`]
/// (y pointing up, uniform scale, centred).
#[derive(Clone)]
pub struct Frame {
    pixmap: Pixmap,
    scale: f32,
    offset: (f32, f32),
}

impl Frame {
    /// A white frame with the view [0, width] × [0, height].
    pub fn new(width: u32, height: u32) -> Self {
        let mut pixmap = Pixmap::new(width.max(1), height.max(1)).expect("non-zero size");
        pixmap.fill(Color::WHITE);
        Frame { pixmap, scale: 1.0, offset: (0.0, 0.0) }
    }

    /// Width in pixels.
    pub fn width(&self) -> u32 {
        self.pixmap.width()
    }

    /// Height in pixels.
    pub fn height(&self) -> u32 {
        self.pixmap.height()
    }

    /// Shows the world rectangle [x0, x1] × [y0, y1], fitted and centred.
    pub fn view(&mut self, x0: f32, x1: f32, y0: f32, y1: f32) {
        let (w, h) = (self.width() as f32, self.height() as f32);
        self.scale = (w / (x1 - x0)).min(h / (y1 - y0));
        let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
        self.offset = (w / 2.0 - cx * self.scale, h / 2.0 + cy * self.scale);
    }

    fn px(&self, x: f32, y: f32) -> (f32, f32) {
        (self.offset.0 + x * self.scale, self.offset.1 - y * self.scale)
    }

    fn paint(rgb: Rgb) -> Paint<'static> {
        let mut p = Paint::default();
        p.set_color_rgba8(rgb[0], rgb[1], rgb[2], 255);
        p.anti_alias = true;
        p
    }

    /// Fills the whole frame.
    pub fn clear(&mut self, rgb: Rgb) {
        self.pixmap.fill(Color::from_rgba8(rgb[0], rgb[1], rgb[2], 255));
    }

    /// Fills the polygon through `points` (world coordinates).
    pub fn polygon(&mut self, points: &[(f32, f32)], rgb: Rgb) {
        let mut pb = PathBuilder::new();
        for (i, (x, y)) in points.iter().enumerate() {
            let (px, py) = self.px(*x, *y);
            if i == 0 {
                pb.move_to(px, py);
            } else {
                pb.line_to(px, py);
            }
        }
        pb.close();
        if let Some(path) = pb.finish() {
            self.pixmap.fill_path(&path, &Self::paint(rgb), FillRule::Winding, Transform::identity(), None);
        }
    }

    /// A rectangle of size `w × h` centred at (cx, cy), rotated by `angle` radians
    /// (counter-clockwise).
    pub fn rect(&mut self, cx: f32, cy: f32, w: f32, h: f32, angle: f32, rgb: Rgb) {
        let (s, c) = angle.sin_cos();
        let corner = |dx: f32, dy: f32| (cx + dx * c - dy * s, cy + dx * s + dy * c);
        let pts = [
            corner(-w / 2.0, -h / 2.0),
            corner(w / 2.0, -h / 2.0),
            corner(w / 2.0, h / 2.0),
            corner(-w / 2.0, h / 2.0),
        ];
        self.polygon(&pts, rgb);
    }

    /// A line of `width` world units.
    pub fn line(&mut self, a: (f32, f32), b: (f32, f32), width: f32, rgb: Rgb) {
        let mut pb = PathBuilder::new();
        let (ax, ay) = self.px(a.0, a.1);
        let (bx, by) = self.px(b.0, b.1);
        pb.move_to(ax, ay);
        pb.line_to(bx, by);
        if let Some(path) = pb.finish() {
            let stroke = Stroke { width: (width * self.scale).max(1.0), ..Stroke::default() };
            self.pixmap.stroke_path(&path, &Self::paint(rgb), &stroke, Transform::identity(), None);
        }
    }

    /// A filled circle.
    pub fn circle(&mut self, cx: f32, cy: f32, r: f32, rgb: Rgb) {
        let (px, py) = self.px(cx, cy);
        if let Some(path) = PathBuilder::from_circle(px, py, (r * self.scale).max(0.5)) {
            self.pixmap.fill_path(&path, &Self::paint(rgb), FillRule::Winding, Transform::identity(), None);
        }
    }

    /// A circle outline.
    pub fn ring(&mut self, cx: f32, cy: f32, r: f32, width: f32, rgb: Rgb) {
        let (px, py) = self.px(cx, cy);
        if let Some(path) = PathBuilder::from_circle(px, py, (r * self.scale).max(0.5)) {
            let stroke = Stroke { width: (width * self.scale).max(1.0), ..Stroke::default() };
            self.pixmap.stroke_path(&path, &Self::paint(rgb), &stroke, Transform::identity(), None);
        }
    }

    /// The pixels, RGBA row-major.
    pub fn rgba(&self) -> &[u8] {
        self.pixmap.data()
    }

    /// The frame as PNG bytes.
    pub fn png(&self) -> Result<Vec<u8>, RenderError> {
        self.pixmap.encode_png().map_err(|e| RenderError::Encode { what: "png", detail: e.to_string() })
    }

    /// Writes the frame as a PNG file.
    pub fn save_png(&self, path: &Path) -> Result<(), RenderError> {
        dycot_interface::files::write_replacing(path, &self.png()?, 0o644)
            .map_err(|error| RenderError::Io { path: path.display().to_string(), error })
    }
}

/// Encodes `frames` (all the size of the first) as an animated GIF that loops, `delay_cs`
/// hundredths of a second per frame.
pub fn gif(frames: &[Frame], delay_cs: u16) -> Result<Vec<u8>, RenderError> {
    let enc = |e: gif::EncodingError| RenderError::Encode { what: "gif", detail: e.to_string() };
    let Some(first) = frames.first() else {
        return Err(RenderError::Encode { what: "gif", detail: "no frames".into() });
    };
    let (w, h) = (first.width() as u16, first.height() as u16);
    let mut out = Vec::new();
    {
        let mut e = gif::Encoder::new(&mut out, w, h, &[]).map_err(enc)?;
        e.set_repeat(gif::Repeat::Infinite).map_err(enc)?;
        for f in frames {
            let mut rgba = f.rgba().to_vec();
            if f.width() as u16 != w || f.height() as u16 != h {
                return Err(RenderError::Encode { what: "gif", detail: "frames differ in size".into() });
            }
            // Speed 10: a good palette at a fraction of the quantiser's slowest setting.
            let mut frame = gif::Frame::from_rgba_speed(w, h, &mut rgba, 10);
            frame.delay = delay_cs;
            e.write_frame(&frame).map_err(enc)?;
        }
    }
    Ok(out)
}

/// Writes `frames` as an animated GIF file.
pub fn save_gif(frames: &[Frame], delay_cs: u16, path: &Path) -> Result<(), RenderError> {
    dycot_interface::files::write_replacing(path, &gif(frames, delay_cs)?, 0o644)
        .map_err(|error| RenderError::Io { path: path.display().to_string(), error })
}
