//! `hyperdet synth`: writes the synthetic world in the TruckScenes format, or with
//! `--format omnihd` in the OmniHD-Scenes layout with that dataset's rig (passenger car, six
//! radars, one top LiDAR; `Preset::for_format`, docs/omnihd.md).
//!
//! `--preset` is `smoke`, `mini` or a TOML file: a custom preset names only the keys it changes
//! and starts from `mini` (unknown keys are errors; values are validated with messages that
//! name the key). `--seed`, `--scenes` and `--keyframes` override the preset.

use anyhow::{Context, Result, bail};
use hyperdet_data::synth::{self, OutputFormat, OutputPolicy, Preset, Summary};
use std::path::{Path, PathBuf};

/// Arguments of `hyperdet synth`.
#[derive(Debug, Clone, clap::Args)]
pub struct SynthArgs {
    /// `smoke`, `mini`, or a TOML file with the keys to change (starting from `mini`).
    #[arg(long, default_value = "smoke")]
    pub preset: String,
    /// On-disk format: `truckscenes` (default) or `omnihd` (also puts OmniHD-Scenes' rig on
    /// the ego). Default: the preset's own `format` key.
    #[arg(long, value_parser = parse_format)]
    pub format: Option<OutputFormat>,
    /// Output dataset root (must not exist or be empty, unless --force).
    #[arg(long, required_unless_present = "print_preset")]
    pub out: Option<PathBuf>,
    /// Master seed (scene i depends only on the seed and i).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Number of scenes.
    #[arg(long)]
    pub scenes: Option<usize>,
    /// Keyframes per scene (2 Hz).
    #[arg(long)]
    pub keyframes: Option<usize>,
    /// Replace an existing dataset at --out.
    #[arg(long)]
    pub force: bool,
    /// Print the resolved preset as TOML and exit.
    #[arg(long)]
    pub print_preset: bool,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
}

/// `hyperdet synth`.
pub fn main(a: &SynthArgs) -> Result<()> {
    let preset = load_preset(&a.preset)?;
    let format = a.format.unwrap_or(preset.format);
    let preset = preset.for_format(format);
    let preset = resolve(
        preset,
        &Overrides {
            seed: a.seed,
            scenes: a.scenes,
            keyframes: a.keyframes,
        },
    )?;
    if a.print_preset {
        print!("{}", toml::to_string(&preset)?);
        return Ok(());
    }
    let Some(out) = &a.out else {
        bail!("--out DIR is required");
    };
    let start = std::time::Instant::now();
    let summary = run(&preset, out, a.force, a.quiet)?;
    print!("{}", render(&summary, start.elapsed().as_secs_f64()));
    Ok(())
}

fn parse_format(s: &str) -> std::result::Result<OutputFormat, String> {
    s.parse()
}

/// Command-line overrides of a preset.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Overrides {
    pub seed: Option<u64>,
    pub scenes: Option<usize>,
    pub keyframes: Option<usize>,
}

/// Resolves `--preset`: a built-in name or a TOML file.
pub fn load_preset(spec: &str) -> Result<Preset> {
    if let Some(p) = Preset::builtin(spec) {
        return Ok(p);
    }
    let path = Path::new(spec);
    if !path.exists() {
        bail!(
            "preset {spec:?} is neither a built-in preset ({}) nor an existing TOML file",
            Preset::BUILTIN.join(", ")
        );
    }
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("reading preset {}", path.display()))?;
    parse_preset(&text).with_context(|| format!("preset {}", path.display()))
}

/// Parses a TOML preset (starting from `mini`).
pub fn parse_preset(text: &str) -> Result<Preset> {
    let mut p: Preset = toml::from_str(text).map_err(|e| anyhow::anyhow!("{e}"))?;
    if p.name.is_empty() {
        p.name = "custom".into();
    }
    Ok(p)
}

/// Applies the overrides and validates.
pub fn resolve(mut p: Preset, o: &Overrides) -> Result<Preset> {
    if let Some(s) = o.seed {
        p.seed = s;
    }
    if let Some(n) = o.scenes {
        p.scenes = n;
    }
    if let Some(k) = o.keyframes {
        p.keyframes = k;
    }
    p.validate()?;
    Ok(p)
}

/// Runs the generation with a progress bar on stderr.
pub fn run(preset: &Preset, out: &Path, overwrite: bool, quiet: bool) -> Result<Summary> {
    let total = synth::total_readings(preset);
    let bar = crate::run::progress::bar(
        total,
        quiet,
        &format!("synth {} ({} scenes, readings)", preset.name, preset.scenes),
    );
    let progress = |n: u64| bar.inc(n);
    let summary = synth::generate(out, preset, OutputPolicy { overwrite }, &progress)
        .with_context(|| format!("generating the synthetic world into {}", out.display()))?;
    bar.finish_and_clear();
    Ok(summary)
}

/// A short human-readable report.
pub fn render(s: &Summary, seconds: f64) -> String {
    let mut areas = std::collections::BTreeMap::<&str, usize>::new();
    for a in &s.areas {
        *areas.entry(a.as_str()).or_default() += 1;
    }
    let areas: Vec<String> = areas.iter().map(|(a, n)| format!("{a} {n}")).collect();
    format!(
        "wrote {} ({}): {} scenes ({}), {} keyframes, {} sample_data, {} annotations, {} radar returns, {} LiDAR points, {:.1} MB of point files in {:.1} s\n",
        s.root.display(),
        s.version,
        s.scenes,
        areas.join(", "),
        s.keyframes,
        s.sample_data,
        s.annotations,
        s.radar_points,
        s.lidar_points,
        s.bytes as f64 / 1e6,
        seconds
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn custom_preset_overrides_keys_and_rejects_unknown_ones() {
        let p = parse_preset("scenes = 3\n[radar]\nmax_detections = 500\n").unwrap();
        assert_eq!(p.scenes, 3);
        assert_eq!(p.radar.max_detections, 500);
        assert_eq!(p.keyframes, Preset::mini().keyframes);
        let e = parse_preset("[radar]\nmax_detection = 500\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("max_detection"), "{e}");
        let bad = parse_preset("[lidar]\ndropout = 2.0\n").unwrap();
        let e = resolve(bad, &Overrides::default()).unwrap_err().to_string();
        assert!(e.contains("lidar.dropout"), "{e}");
        let e = resolve(
            Preset::smoke(),
            &Overrides {
                scenes: Some(0),
                ..Default::default()
            },
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("`scenes`"), "{e}");
        assert!(load_preset("no-such-preset").is_err());
        // A printed preset (`--print-preset`) reads back as the same preset.
        let smoke = Preset::smoke();
        assert_eq!(
            parse_preset(&toml::to_string(&smoke).unwrap()).unwrap(),
            smoke
        );
    }
}
