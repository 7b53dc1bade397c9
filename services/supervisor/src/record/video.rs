//! An episode's MP4: the agentview and wrist cameras side by side at the control rate (20 fps),
//! with a caption band under them (the step, the delivered CoT's immediate goal, corrupted or
//! clean). Frames are composed here and fed raw to Debian's `ffmpeg` over a pipe (H.264).

use anyhow::{bail, Context, Result};
use plotters::prelude::*;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

/// One camera image's side, pixels (the simulator renders 256x256).
pub const CAMERA_SIZE: u32 = 256;
/// The caption band's height, pixels.
pub const CAPTION_HEIGHT: u32 = 48;
/// A frame: two cameras side by side over the caption band.
pub const FRAME_WIDTH: u32 = 2 * CAMERA_SIZE;
pub const FRAME_HEIGHT: u32 = CAMERA_SIZE + CAPTION_HEIGHT;
/// The control rate: one frame a step.
pub const FPS: u32 = 20;

/// What the caption of one frame says.
pub struct Caption<'a> {
    pub step: u32,
    /// The delivered CoT's text, if one had come for this step's chunk.
    pub cot: Option<&'a str>,
    pub corrupted: bool,
}

/// The sentence a caption shows: the CoT's immediate goal (`cot::goal_sentence`, as the skill
/// actor reads it), or the CoT's start, cut to fit the band.
pub fn caption_text(cot: &str) -> String {
    let sentence = cotbus_libero::cot::goal_sentence(cot).unwrap_or(cot).trim();
    const MAX: usize = 70;
    if sentence.chars().count() > MAX {
        sentence.chars().take(MAX - 1).collect::<String>() + "…"
    } else {
        sentence.to_string()
    }
}

/// Composes one frame: `agentview | wrist` (RGB rows, 256x256 each) over the caption.
pub fn compose(agentview: &[u8], wrist: &[u8], caption: &Caption) -> Result<Vec<u8>> {
    let side = CAMERA_SIZE as usize;
    if agentview.len() != side * side * 3 || wrist.len() != side * side * 3 {
        bail!("camera images of {} and {} bytes, not {side}x{side} RGB", agentview.len(), wrist.len());
    }
    let (w, h) = (FRAME_WIDTH as usize, FRAME_HEIGHT as usize);
    let mut frame = vec![0u8; w * h * 3];
    for row in 0..side {
        let out = &mut frame[row * w * 3..(row + 1) * w * 3];
        out[..side * 3].copy_from_slice(&agentview[row * side * 3..(row + 1) * side * 3]);
        out[side * 3..].copy_from_slice(&wrist[row * side * 3..(row + 1) * side * 3]);
    }
    draw_caption(&mut frame[side * w * 3..], caption)?;
    Ok(frame)
}

/// Draws the caption into its band (RGB rows, FRAME_WIDTH x CAPTION_HEIGHT).
fn draw_caption(band: &mut [u8], caption: &Caption) -> Result<()> {
    if !crate::plot::font_ready() {
        bail!("the caption font is missing (apt-get install fonts-dejavu-core)");
    }
    let (background, verdict) = match (caption.cot, caption.corrupted) {
        (None, _) => (RGBColor(60, 60, 60), "no CoT yet"),
        (Some(_), true) => (RGBColor(150, 25, 25), "CORRUPTED"),
        (Some(_), false) => (RGBColor(25, 95, 40), "clean"),
    };
    let root = BitMapBackend::with_buffer(band, (FRAME_WIDTH, CAPTION_HEIGHT)).into_drawing_area();
    root.fill(&background).map_err(|e| anyhow::anyhow!("caption: {e}"))?;
    let small = ("sans-serif", 13).into_font().color(&WHITE);
    let text = caption.cot.map(caption_text).unwrap_or_default();
    root.draw(&Text::new(format!("step {}   delivered CoT: {verdict}", caption.step), (6, 5), small.clone()))
        .map_err(|e| anyhow::anyhow!("caption: {e}"))?;
    root.draw(&Text::new(text, (6, 25), ("sans-serif", 14).into_font().color(&WHITE)))
        .map_err(|e| anyhow::anyhow!("caption: {e}"))?;
    root.present().map_err(|e| anyhow::anyhow!("caption: {e}"))?;
    Ok(())
}

/// An MP4 being written: ffmpeg reading raw RGB frames on its stdin.
pub struct Mp4 {
    /// None once finished.
    child: Option<Child>,
    path: PathBuf,
    pub frames: u32,
}

impl Mp4 {
    /// Starts ffmpeg writing `path` (an .mp4) at [`FPS`] from frames of `width` x `height`.
    pub fn create(path: &Path, width: u32, height: u32) -> Result<Self> {
        let child = Command::new("ffmpeg")
            .args(["-hide_banner", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24"])
            .args(["-s", &format!("{width}x{height}"), "-r", &FPS.to_string(), "-i", "-", "-an"])
            .args(["-c:v", "libx264", "-preset", "veryfast", "-pix_fmt", "yuv420p", "-movflags", "+faststart"])
            .args(["-f", "mp4", "-y"])
            .arg(path)
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .context("cannot run ffmpeg (apt-get install ffmpeg; scripts/setup.sh installs it)")?;
        Ok(Self { child: Some(child), path: path.to_path_buf(), frames: 0 })
    }

    /// Appends one frame (RGB rows).
    pub fn push(&mut self, frame: &[u8]) -> Result<()> {
        let stdin = self.child.as_mut().and_then(|c| c.stdin.as_mut()).context("ffmpeg's stdin is closed")?;
        stdin.write_all(frame).with_context(|| format!("ffmpeg writing {} stopped", self.path.display()))?;
        self.frames += 1;
        Ok(())
    }

    /// Ends the stream and waits for ffmpeg to finish the file.
    pub fn finish(mut self) -> Result<u32> {
        let mut child = self.child.take().context("finished twice")?;
        drop(child.stdin.take());
        let out = child.wait_with_output().context("waiting for ffmpeg")?;
        if !out.status.success() {
            bail!("ffmpeg failed writing {}: {}", self.path.display(), String::from_utf8_lossy(&out.stderr).trim());
        }
        Ok(self.frames)
    }
}

impl Drop for Mp4 {
    /// An MP4 abandoned unfinished (an attempt that was re-run): its ffmpeg is stopped.
    fn drop(&mut self) {
        if let Some(mut child) = self.child.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// Runs ffmpeg with `args`, saying what failed.
fn ffmpeg(args: &[&str], what: &Path) -> Result<()> {
    let out = Command::new("ffmpeg")
        .args(["-hide_banner", "-loglevel", "error", "-y"])
        .args(args)
        .output()
        .context("cannot run ffmpeg (apt-get install ffmpeg; scripts/setup.sh installs it)")?;
    if !out.status.success() {
        bail!("ffmpeg failed writing {}: {}", what.display(), String::from_utf8_lossy(&out.stderr).trim());
    }
    Ok(())
}

/// `left` and `right` side by side in one video; the shorter holds its last frame.
pub fn side_by_side(left: &Path, right: &Path, out: &Path) -> Result<()> {
    let (l, r, o) = (left.to_string_lossy(), right.to_string_lossy(), out.to_string_lossy());
    ffmpeg(
        &["-i", &l, "-i", &r, "-filter_complex", "[0:v][1:v]hstack=inputs=2:shortest=0[v]", "-map", "[v]"]
            .into_iter()
            .chain(["-c:v", "libx264", "-preset", "veryfast", "-pix_fmt", "yuv420p", "-movflags", "+faststart", &o])
            .collect::<Vec<_>>(),
        out,
    )
}

/// A GIF of `video` small enough for a README: 10 fps, 640 pixels wide, a 64-colour palette.
pub fn gif(video: &Path, out: &Path) -> Result<()> {
    let filter =
        "fps=10,scale=640:-1:flags=lanczos,split[a][b];[a]palettegen=max_colors=64[p];[b][p]paletteuse=dither=bayer";
    ffmpeg(&["-i", &video.to_string_lossy(), "-vf", filter, "-loop", "0", &out.to_string_lossy()], out)
}
