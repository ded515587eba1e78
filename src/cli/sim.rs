//! `spherevo sim --out PATH`: renders a synthetic flight of the rig through
//! the textured hallway (DESIGN.md): a bag when PATH ends in `.mcap`,
//! otherwise a folder of `cam{i}/{n:06}.png` + `groundtruth.tum` (the
//! renderer's `T_world_rig`, hallway frame) + `rig.toml`.
//!
//! With the defaults (`--seed S`, 300 frames at 30 fps, the built-in rig,
//! procedural textures) the frames are exactly those `replay` renders for
//! its built-in flight of the same seed. Frames are rendered and written one
//! frame set at a time, so a 3000-frame flight needs no more memory than a
//! short one.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use crate::bag::BagWriter;
use crate::config::{Rig, RigConfig};
use crate::pipeline::TumWriter;
use crate::sim::flight::Flight;
use crate::sim::hallway::Hallway;
use crate::sim::render::{RenderOptions, Renderer, Scene, BUILTIN_FPS, BUILTIN_FRAMES};
use crate::sim::texture::{write_png_mono8, Texture};
use crate::track::ImageView;

use super::CliError;

#[derive(Args, Debug, Clone)]
pub struct SimArgs {
    /// Output: `*.mcap` for a bag, anything else for a folder of PNGs.
    #[arg(long)]
    pub out: PathBuf,
    /// Frame sets to render (the built-in flight loops every 21-24 s).
    #[arg(long, default_value_t = BUILTIN_FRAMES as u64)]
    pub frames: u64,
    /// Frame sets per second.
    #[arg(long, default_value_t = BUILTIN_FPS)]
    pub fps: f64,
    /// Seed of the path, the procedural textures and the sensor noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Rig file (default: the built-in rig, config/rig-uav.toml).
    #[arg(long)]
    pub rig: Option<PathBuf>,
    /// Photographs for the walls (PNG, grey or colour; repeatable: faces
    /// take them in turn). Default: procedural textures.
    #[arg(long)]
    pub texture: Vec<PathBuf>,
    /// Standard deviation of the sensor noise added to every pixel, in grey
    /// levels of the 8-bit image.
    #[arg(long, default_value_t = RenderOptions::default().noise_sigma)]
    pub noise_px: f64,
    /// Flight path: `builtin` (a smooth closed loop through the hallway,
    /// translating and rotating on all axes at small-UAV speeds).
    #[arg(long, default_value = "builtin")]
    pub trajectory: String,
    /// Sub-frames averaged for motion blur over the exposure (1 = none, <= 16).
    #[arg(long, default_value_t = 1)]
    pub blur: u32,
}

/// Where the frames go.
enum Output {
    Bag(Box<BagWriter>),
    Folder {
        dir: PathBuf,
        tum: TumWriter<BufWriter<File>>,
    },
}

fn io_err(path: &Path, what: &str, e: impl std::fmt::Display) -> CliError {
    format!("{}: {what}: {e}", path.display()).into()
}

pub fn run(args: &SimArgs) -> Result<u64, CliError> {
    if args.frames == 0 {
        return Err("--frames must be at least 1".into());
    }
    if !(args.fps.is_finite() && args.fps > 0.0) {
        return Err(format!("--fps {}: expected a positive rate", args.fps).into());
    }
    if !(args.noise_px.is_finite() && args.noise_px >= 0.0) {
        return Err(format!(
            "--noise-px {}: expected a non-negative number",
            args.noise_px
        )
        .into());
    }
    if !(1..=16).contains(&args.blur) {
        return Err(format!("--blur {}: expected 1..=16 sub-frames", args.blur).into());
    }
    let flight = match args.trajectory.as_str() {
        "builtin" => Flight::builtin(args.seed),
        other => {
            return Err(format!("--trajectory {other}: unknown (expected `builtin`)").into());
        }
    };
    let rig_cfg = match &args.rig {
        Some(p) => RigConfig::load(p)?,
        None => RigConfig::builtin_uav(),
    };
    let rig = Rig::from_cameras(&rig_cfg.cameras);
    let hallway = Hallway::default();
    let scene = if args.texture.is_empty() {
        Scene::procedural(&hallway, args.seed)
    } else {
        let mut textures = Vec::with_capacity(args.texture.len());
        for p in &args.texture {
            textures.push(Arc::new(Texture::from_png(p)?));
        }
        Scene::from_textures(&hallway, &textures).ok_or("no texture given")?
    };
    let opts = RenderOptions {
        seed: args.seed,
        noise_sigma: args.noise_px,
        motion_blur_samples: args.blur,
        ..RenderOptions::default()
    };
    let renderer = Renderer::new(&rig, scene, opts);

    let is_bag = args.out.extension().is_some_and(|e| e == "mcap");
    let mut out = if is_bag {
        Output::Bag(Box::new(BagWriter::create_with_ground_truth(
            &args.out, &rig_cfg,
        )?))
    } else {
        std::fs::create_dir_all(&args.out).map_err(|e| io_err(&args.out, "cannot create", e))?;
        for i in 0..rig.cameras.len() {
            let d = args.out.join(format!("cam{i}"));
            std::fs::create_dir_all(&d).map_err(|e| io_err(&d, "cannot create", e))?;
        }
        let rig_path = args.out.join("rig.toml");
        std::fs::write(&rig_path, rig_cfg.to_toml_string())
            .map_err(|e| io_err(&rig_path, "cannot write", e))?;
        let gt_path = args.out.join("groundtruth.tum");
        let f = File::create(&gt_path).map_err(|e| io_err(&gt_path, "cannot create", e))?;
        Output::Folder {
            dir: args.out.clone(),
            tum: TumWriter::new(BufWriter::new(f)),
        }
    };

    let t0 = Instant::now();
    let bar = ProgressBar::new(args.frames);
    if let Ok(style) = ProgressStyle::with_template("sim [{bar:40}] {pos}/{len} eta {eta}") {
        bar.set_style(style.progress_chars("=> "));
    }
    let mut buffers = renderer.new_buffers();
    for n in 0..args.frames {
        let (t_s, t_world_rig) = renderer.render_frame_set(&flight, n, args.fps, &mut buffers);
        let timestamp_ns = (t_s * 1e9).round() as u64;
        match &mut out {
            Output::Bag(w) => {
                let mut views = Vec::with_capacity(buffers.len());
                for (k, buf) in buffers.iter().enumerate() {
                    let (w, h) = renderer.image_size(k).unwrap_or((0, 0));
                    views.push(ImageView::new(buf, w, h, w)?);
                }
                w.write_frame_set(timestamp_ns, &views, Some(&t_world_rig))?;
            }
            Output::Folder { dir, tum } => {
                for (k, buf) in buffers.iter().enumerate() {
                    let (w, h) = renderer.image_size(k).unwrap_or((0, 0));
                    let p = dir.join(format!("cam{k}")).join(format!("{n:06}.png"));
                    write_png_mono8(&p, w as u32, h as u32, buf)?;
                }
                let gt_path = dir.join("groundtruth.tum");
                tum.write(timestamp_ns, &t_world_rig)
                    .map_err(|e| io_err(&gt_path, "cannot write", e))?;
            }
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    match out {
        Output::Bag(w) => {
            w.finish()?;
        }
        Output::Folder { dir, mut tum } => {
            let gt_path = dir.join("groundtruth.tum");
            tum.flush()
                .map_err(|e| io_err(&gt_path, "cannot write", e))?;
            let mut f = tum.into_inner();
            f.flush().map_err(|e| io_err(&gt_path, "cannot write", e))?;
        }
    }
    println!(
        "rendered {} frame sets of {} cameras to {} in {:.1} s",
        args.frames,
        rig.cameras.len(),
        args.out.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(args.frames)
}
