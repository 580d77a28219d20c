//! `safemargin` command-line tool, a thin shell over the library's `safemargin::app`: parses
//! the arguments (clap), starts logging, calls the command's function, prints what it
//! returns and turns the outcome into an exit code (3: the promise refuted).

#![forbid(unsafe_code)]

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand};
use safemargin::app;
use safemargin::config::{Config, Methods, Preset, StructureSpec};
use safemargin::margin::risk::Criterion;
use safemargin::margin::NearestRule;
use safemargin::phantom::{SwabOptions, TumorPlacement, TumorShape, DEFAULT_EXPOSED_DIRECTION};
use safemargin::registration::IcpMetric;
use safemargin::volume::seg::SegmentSelector;

#[derive(Parser)]
#[command(name = "safemargin", version, about = "Registration-aware safety margins around kidney tumors for robot-assisted partial nephrectomy")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Built-in phantom end to end; prints the variable vs uniform comparison.
    Demo {
        /// Output directory (default `safemargin-demo`, replaced on each run; an explicit
        /// --out that exists needs --overwrite).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Seed of the phantom and its simulated swab (--seed drives the ensemble).
        #[arg(long, default_value_t = 1)]
        case_seed: u64,
        /// A structure the cut must not enter, SEGMENT[:TOLERANCE] (repeatable; tolerance
        /// default 0.05). The built-in phantom has `collecting system`, scored by default.
        #[arg(long = "structure", value_name = "SEGMENT[:TOLERANCE]", value_parser = parse_structure)]
        structures: Vec<StructureSpec>,
        #[command(flatten)]
        common: Common,
    },
    /// The ROS node's live preview replayed on the built-in phantom's traced swab (the shipped
    /// bag's path): a variable margin every --every points, as the node computes it while the
    /// surgeon swabs. Writes preview.json, preview.png (the error at the tumor converging, the
    /// preview margins on a slice with the collecting system) and preview-guidance.png.
    Preview {
        /// Output directory (default `safemargin-preview`, replaced on each run).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Seed of the phantom and its traced swab (--seed drives the ensembles).
        #[arg(long, default_value_t = 1)]
        case_seed: u64,
        /// New swab points between previews (the node's preview.every_points).
        #[arg(long, default_value_t = 50)]
        every: usize,
        /// Ensemble size of a preview (preview.n_registrations).
        #[arg(long, default_value_t = 2000)]
        preview_nr: usize,
        /// Risk tolerance of a preview (preview.alpha).
        #[arg(long, default_value_t = 0.05)]
        preview_alpha: f64,
        #[command(flatten)]
        common: Common,
    },
    /// Segmentation + swab + initial guess → margin, meshes, report.
    Plan {
        /// Segmentation: .seg.nrrd, labelmap .nrrd, .nii or .nii.gz.
        #[arg(long)]
        segmentation: PathBuf,
        /// Kidney segment: name (case-insensitive) or label value.
        #[arg(long, default_value = "kidney")]
        kidney_segment: String,
        /// Tumor segment: name or label value.
        #[arg(long, default_value = "tumor")]
        tumor_segment: String,
        /// Take the tumor from this second file.
        #[arg(long)]
        tumor_file: Option<PathBuf>,
        /// Use this kidney surface (STL, image LPS mm) instead of extracting it.
        #[arg(long)]
        surface: Option<PathBuf>,
        /// Swab points, robot frame, CSV with header x,y,z (mm).
        #[arg(long)]
        swab: PathBuf,
        /// Initial guess of image_from_robot (JSON matrix / translation+quaternion, or text).
        #[arg(long)]
        guess: PathBuf,
        /// Ground-truth image_from_robot, when known (simulations): reported, not used.
        #[arg(long)]
        truth: Option<PathBuf>,
        /// A structure the cut must not enter, SEGMENT[:TOLERANCE] (repeatable; tolerance
        /// default 0.05): a segment of --segmentation, or of --structures-from.
        #[arg(long = "structure", value_name = "SEGMENT[:TOLERANCE]", value_parser = parse_structure)]
        structures: Vec<StructureSpec>,
        /// The segmentation holding the --structure segments, when not --segmentation (e.g.
        /// a separate calyx segmentation on its own grid).
        #[arg(long)]
        structures_from: Option<PathBuf>,
        /// Output directory (an existing one needs --overwrite and is replaced atomically).
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        common: Common,
    },
    /// Generate a phantom case (procedural kidney or tumor implanted into a given kidney) and
    /// a simulated swab with its ground truth.
    Phantom {
        /// Output directory: segmentation.seg.nrrd, swab.csv, guess.json, truth.json.
        #[arg(long)]
        out: PathBuf,
        /// Implant the tumor into this kidney segmentation instead of generating a kidney.
        #[arg(long)]
        kidney_from: Option<PathBuf>,
        /// With --kidney-from: the kidney segment (name, case-insensitive, or label value).
        #[arg(long, default_value = "kidney")]
        kidney_segment: String,
        /// Tumor shape: an ellipsoid, or an irregular star-shaped solid (--roughness).
        #[arg(long, value_enum, default_value = "ellipsoid")]
        tumor_shape: ShapeArg,
        /// Tumor diameter (mm); for an ellipsoid, up to three values.
        #[arg(long, num_args = 1..=3, default_values_t = [25.0])]
        tumor_diameter: Vec<f64>,
        /// Irregular tumors: radius variation (fraction).
        #[arg(long, default_value_t = 0.15)]
        roughness: f64,
        /// Depth of the tumor centre below the kidney surface (mm).
        #[arg(long, default_value_t = 5.0, allow_hyphen_values = true)]
        tumor_depth: f64,
        /// Points of the simulated swab.
        #[arg(long, default_value_t = 553)]
        swab_points: usize,
        /// Tool-tip noise of the simulated swab, σ per axis (mm).
        #[arg(long, default_value_t = 1.0)]
        swab_noise: f64,
        /// Fraction of the exposed kidney surface the swab covers (0–1].
        #[arg(long, default_value_t = 0.5)]
        coverage: f64,
        /// Seed of the phantom and its swab.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Replace an existing output directory.
        #[arg(long)]
        overwrite: bool,
        /// Print what was written as JSON on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Time the pipeline per phase (built-in phantom, or the shipped kidney with --real).
    Bench {
        /// Implant a 25 mm tumor into this kidney segmentation instead of the phantom.
        #[arg(long)]
        real: Option<PathBuf>,
        /// With --real: the kidney segment (name, case-insensitive, or label value).
        #[arg(long, default_value = "right kidney")]
        real_segment: String,
        /// Also time writing every output.
        #[arg(long)]
        outputs: bool,
        /// Instead of the benchmark, export the ensemble problem for other ICP libraries
        /// (bench/peers/run.sh) into this directory, with our rates on those members.
        #[arg(long)]
        export_peers: Option<PathBuf>,
        /// Members exported with --export-peers.
        #[arg(long, default_value_t = 1000)]
        peer_members: usize,
        #[command(flatten)]
        common: Common,
    },
    /// rosbag2 MCAP bags: make the phantom bag, summarise, play into the graph.
    Bag {
        #[command(subcommand)]
        command: BagCommand,
    },
    /// Does the margin keep its promise, and where does it break? Simulated surgeries with a
    /// truth independent of the model (swab of the true surface, tumor at its own
    /// resolution, judged against the displayed cut surface) in one scenario: positive-margin
    /// rate per α with its 95 % interval and verdict (kept: upper end below 2α; refuted:
    /// lower end above α; else inconclusive), the ensemble's error against the true error,
    /// and out-of-sample risk. Every finished surgery is journaled in the output directory:
    /// a killed run started again resumes. `--shard K/N` runs a slice; `validate merge`
    /// combines slices. Exits 3 when a scenario expected to keep the promise is refuted.
    #[command(args_conflicts_with_subcommands = true)]
    Validate {
        #[command(subcommand)]
        command: Option<ValidateCommand>,
        /// Output directory (journal.jsonl, calibration.csv, calibration.png, surgeries.csv,
        /// registrations.csv, validate.json, profile.json); default `safemargin-validate`. A
        /// directory with the journal of the same campaign and slice is resumed; an explicit
        /// --out holding anything else needs --overwrite.
        #[arg(long)]
        out: Option<PathBuf>,
        /// The scenario (see --list-scenarios).
        #[arg(long, default_value = "nominal")]
        scenario: String,
        /// List the scenarios and exit.
        #[arg(long)]
        list_scenarios: bool,
        /// Reduced run: 40 surgeries (instead of 200), Nr 2000, α ∈ {0.1, 0.05, 0.01}.
        #[arg(long)]
        quick: bool,
        /// Simulated surgeries M (default 200, quick 40).
        #[arg(long)]
        surgeries: Option<usize>,
        /// Nr per surgery (default 2000; α·Nr must be at least 20 for every α).
        #[arg(long)]
        registrations: Option<usize>,
        /// Grow each α's margin from the first ⌈20/α⌉ members (the fewest α·Nr ≥ 20 allows)
        /// instead of Nr; the ensemble is as large as the smallest α needs.
        #[arg(long, conflicts_with = "registrations")]
        nr_per_alpha: bool,
        /// Comma-separated risk tolerances (default 0.1,0.05,0.01).
        #[arg(long, value_delimiter = ',')]
        alphas: Option<Vec<f64>>,
        /// Fresh ensembles for the out-of-sample check (default 10, quick 3).
        #[arg(long)]
        out_of_sample: Option<usize>,
        /// Swab points per surgery (default 553).
        #[arg(long)]
        swab_points: Option<usize>,
        /// Fraction of the exposed surface the swab covers (default 0.5; a scenario with its
        /// own patch keeps it).
        #[arg(long)]
        coverage: Option<f64>,
        /// Run slice K of N (surgeries s with s mod N = K − 1) into --out's journal; combine
        /// the slices with `safemargin validate merge`.
        #[arg(long)]
        shard: Option<safemargin::validate::Shard>,
        /// Print where the time went (per phase) and surgeries per minute.
        #[arg(long)]
        profile: bool,
        /// Surgeries run at once, each parallel inside (0: one per thread; 1: one after
        /// another, which attributes CPU time to the phases). The results do not depend on it.
        #[arg(long, default_value_t = 0)]
        jobs: usize,
        /// The real kidney segmentation for the scenarios on it (real-kidney, partial-volume,
        /// poor-initial-guess); default: $SAFEMARGIN_DATA/kidney_phantom/Kidney_Segmentation.seg.nrrd.
        #[arg(long, value_name = "SEG_NRRD")]
        real_kidney: Option<PathBuf>,
        #[command(flatten)]
        common: Common,
    },
    /// Risk of an existing margin under another ensemble (out-of-sample validation).
    Check {
        /// A run directory of `demo` or `plan` (its margin.seg.nrrd is scored).
        run_dir: PathBuf,
        /// The ensemble to score it under (ensemble.csv format, e.g. another run's).
        #[arg(long)]
        ensemble: PathBuf,
        /// Which margin of the run to score.
        #[arg(long, value_enum, default_value = "variable")]
        method: MethodArg,
        /// What counts as leaving tumor behind (default: the physical surface criterion).
        #[arg(long, value_enum, default_value = "surface")]
        criterion: Criterion,
        /// Print a JSON array on stdout, one object per margin scored.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
enum ValidateCommand {
    /// Combine the slices (`validate --shard K/N` run directories) of one campaign into the
    /// outputs one run would write, byte for byte; checks that they share the configuration
    /// and seeds and hold every surgery exactly once. Exits 3 like `validate`.
    Merge {
        /// The slices' run directories.
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
        /// Where to write the merged outputs.
        #[arg(long)]
        out: PathBuf,
        /// Allow an --out that holds something.
        #[arg(long)]
        overwrite: bool,
        /// Print the summary as JSON (without the per-surgery lists).
        #[arg(long)]
        json: bool,
        /// Print where the time went (per phase, summed over the slices).
        #[arg(long)]
        profile: bool,
    },
}

#[derive(Subcommand)]
enum BagCommand {
    /// Write the built-in phantom's dVRK-like swab bag (PSM1 measured_cp at 100 Hz + coag pedal).
    Make {
        /// Bag directory to write (metadata.yaml and NAME_0.mcap).
        #[arg(long)]
        out: PathBuf,
        /// Seed of the phantom whose swab the bag replays.
        #[arg(long, default_value_t = 1)]
        case_seed: u64,
        /// A tool-tip calibration error along the tool axis (mm; the tip reported deeper than
        /// it touched). Any of these three makes the swab one of the phantom's true surface.
        #[arg(long, default_value_t = 0.0)]
        tool_offset_mm: f64,
        /// The wrist turns the tip's axis from the shaft's by up to this angle (deg, 0–80).
        #[arg(long, default_value_t = 0.0)]
        wrist_tilt_deg: f64,
        /// A smooth deformation between CT and swab: its peak (mm; 40 mm wavelength, crest at
        /// the tumor).
        #[arg(long, default_value_t = 0.0)]
        deformation_mm: f64,
    },
    /// Record kinematics topics from the ROS graph (types PoseStamped, PointStamped, Joy).
    Record {
        /// Bag directory to write (durable: every flushed message survives a crash).
        #[arg(long)]
        out: PathBuf,
        /// Seconds to record.
        #[arg(long, default_value_t = 10.0)]
        duration: f64,
        /// Topics as NAME:TYPE, e.g. /PSM1/measured_cp:geometry_msgs/msg/PoseStamped.
        #[arg(required = true)]
        topics: Vec<String>,
    },
    /// Summarise a bag (directory or .mcap).
    Info {
        /// The bag: a rosbag2 directory or one .mcap file.
        bag: PathBuf,
        /// Print the summary as JSON on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Play a bag's PoseStamped and Joy topics into the ROS graph with the original timing
    /// (run it inside launch_scripts/netns.sh or on a real robot network).
    Play {
        /// The bag: a rosbag2 directory or one .mcap file.
        bag: PathBuf,
        /// Playback speed (2 = twice as fast).
        #[arg(long, default_value_t = 1.0)]
        rate: f64,
        /// Repeat forever.
        #[arg(long = "loop")]
        repeat: bool,
        /// Wait this long for a subscriber before playing (s).
        #[arg(long, default_value_t = 20.0)]
        wait: f64,
        /// Play the bag back to back (stamps shifted each time) for this many seconds: a
        /// sustained stream, e.g. `--rate 10` turns the 100 Hz bag into 1 kHz.
        #[arg(long = "for")]
        for_secs: Option<f64>,
        /// Print what was published as JSON on stdout.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum ShapeArg {
    Ellipsoid,
    Irregular,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum MethodArg {
    Variable,
    Uniform,
    Both,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum MetricArg {
    PointToPoint,
    PointToPlane,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum RuleArg {
    Euclidean,
    Mahalanobis,
}

/// `--structure SEGMENT[:TOLERANCE]`.
fn parse_structure(s: &str) -> Result<StructureSpec, String> {
    StructureSpec::parse(s)
}

/// Options shared by `demo`, `plan`, `validate` and `bench`; each overrides the config file.
#[derive(Args)]
struct Common {
    /// YAML configuration (any subset of keys; see config/).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Parameter set the config file and flags apply to: ours, or the paper's.
    #[arg(long, value_enum, default_value = "default")]
    preset: Preset,
    /// Master seed of every random draw (ensemble noise, perturbations, downsampling).
    #[arg(long)]
    seed: Option<u64>,
    /// Number of registrations Nr (α·Nr must be at least 20).
    #[arg(long)]
    nr: Option<usize>,
    /// Risk tolerance α: the accepted probability that tumor is left behind.
    #[arg(long)]
    alpha: Option<f64>,
    /// The configured tool-tip noise σ (mm). By default σ is estimated from the nominal
    /// registration's residuals and this is a floor the estimate may exceed; with
    /// --sigma-as-given it is used as is. A warning is printed when the two disagree by 25 %.
    #[arg(long)]
    sigma: Option<f64>,
    /// Use --sigma (or the configured σ) as given instead of estimating σ from the residuals.
    #[arg(long)]
    sigma_as_given: bool,
    /// Working grid spacing (mm).
    #[arg(long)]
    spacing: Option<f64>,
    /// ICP error metric of the registration and the ensemble.
    #[arg(long, value_enum)]
    metric: Option<MetricArg>,
    /// Which tumor point a voxel's Mahalanobis distance is measured to (variable margin).
    #[arg(long, value_enum)]
    rule: Option<RuleArg>,
    /// Which margins to grow.
    #[arg(long, value_enum)]
    methods: Option<MethodArg>,
    /// What counts as leaving tumor behind: `surface` (the voxel cubes as displayed; the
    /// default) or `centre` (voxel centres only: half a voxel optimistic, for comparison).
    #[arg(long, value_enum)]
    criterion: Option<Criterion>,
    /// Stop growing when the risk estimate is ≤ α instead of its one-sided 95 % upper bound.
    #[arg(long)]
    stop_on_estimate: bool,
    /// Leave the ensemble's wrong fits out of the risk (default: kept, conservative).
    #[arg(long)]
    exclude_wrong_fits: bool,
    /// Resample the swab points with replacement in every ensemble member.
    #[arg(long)]
    bootstrap: bool,
    /// Show this `safemargin validate` summary (validate.json) in report.html.
    #[arg(long)]
    calibration: Option<PathBuf>,
    /// Replace an existing output directory.
    #[arg(long)]
    overwrite: bool,
    /// No progress bars, warnings only.
    #[arg(long)]
    quiet: bool,
    /// Print a JSON summary on stdout.
    #[arg(long)]
    json: bool,
}

impl Common {
    /// The checked configuration: the preset, the file, then these options.
    fn config(&self) -> anyhow::Result<Config> {
        let overrides = app::Overrides {
            seed: self.seed,
            n_registrations: self.nr,
            alpha: self.alpha,
            sigma_mm: self.sigma,
            sigma_as_given: self.sigma_as_given,
            spacing_mm: self.spacing,
            metric: self.metric.map(|m| match m {
                MetricArg::PointToPoint => IcpMetric::PointToPoint,
                MetricArg::PointToPlane => IcpMetric::PointToPlane,
            }),
            nearest_rule: self.rule.map(|r| match r {
                RuleArg::Euclidean => NearestRule::Euclidean,
                RuleArg::Mahalanobis => NearestRule::Mahalanobis,
            }),
            methods: self.methods.map(MethodArg::methods),
            stop_on_estimate: self.stop_on_estimate,
            criterion: self.criterion,
            exclude_wrong_fits: self.exclude_wrong_fits,
            bootstrap: self.bootstrap,
            calibration: self.calibration.clone(),
        };
        Ok(app::configure(self.preset, self.config.as_deref(), &overrides)?)
    }
}

impl MethodArg {
    fn methods(self) -> Methods {
        match self {
            MethodArg::Variable => Methods::Variable,
            MethodArg::Uniform => Methods::Uniform,
            MethodArg::Both => Methods::Both,
        }
    }
}

fn init_logging(quiet: bool) {
    let default = if quiet { "warn" } else { "info" };
    let filter = app::log_filter(format!("{default},rustdds=error,ros2_client=error"));
    let _ = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_target(false).try_init();
}

fn print_run(s: &app::RunSummary, json: bool, quiet: bool) -> anyhow::Result<()> {
    if json {
        println!("{}", serde_json::to_string_pretty(s)?);
    } else {
        print!("{}", s.text(quiet));
    }
    Ok(())
}

fn run(cli: Cli) -> anyhow::Result<()> {
    let command_line = std::env::args().collect::<Vec<_>>().join(" ");
    match cli.command {
        Command::Demo { out, case_seed, structures, common } => {
            init_logging(common.quiet || common.json);
            let mut config = common.config()?;
            config.structures.extend(structures);
            let bars = app::progress::Bars::new(common.quiet || common.json);
            let (out, overwrite) = match out {
                Some(o) => (o, common.overwrite),
                None => (PathBuf::from("safemargin-demo"), true),
            };
            let s = app::demo(config, case_seed, &out, overwrite, &bars, &command_line)?;
            print_run(&s, common.json, common.quiet)
        }
        Command::Preview { out, case_seed, every, preview_nr, preview_alpha, common } => {
            init_logging(common.quiet || common.json);
            let config = common.config()?;
            let (out, overwrite) = match out {
                Some(o) => (o, common.overwrite),
                None => (PathBuf::from("safemargin-preview"), true),
            };
            let s = app::preview_replay(config, case_seed, every, preview_nr, preview_alpha, &out, overwrite, &command_line)?;
            if common.json {
                println!("{}", serde_json::to_string_pretty(&s)?);
            } else if !common.quiet {
                println!("live preview every {every} points (Nr {preview_nr}, alpha {preview_alpha}; a margin once the error at the tumor is at most {:.1} mm RMS):", s.limit_mm);
                for st in &s.steps {
                    match (st.margin_volume_cm3, st.error_rms_at_tumor_mm, st.overall_risk_upper) {
                        (Some(v), Some(e), Some(u)) => println!("  {:>4} points  error {e:.3} mm  margin {v:.2} cm³  bound {u:.4}  {:.2} s", st.swab_points, st.compute_s),
                        _ => match &st.refused {
                            Some(r) => println!("  {:>4} points  no margin yet: {}  {:.2} s", st.swab_points, r.split(':').next().unwrap_or(r), st.compute_s),
                            None => println!("  {:>4} points  error {:.1} mm: no margin yet  {:.2} s", st.swab_points, st.stopped_at_error_rms_mm.unwrap_or(f64::NAN), st.compute_s),
                        },
                    }
                }
                println!("wrote {}/preview.json, preview.png, preview-guidance.png", s.out.display());
            }
            Ok(())
        }
        Command::Plan { segmentation, kidney_segment, tumor_segment, tumor_file, surface, swab, guess, truth, structures, structures_from, out, common } => {
            init_logging(common.quiet || common.json);
            let mut config = common.config()?;
            config.structures.extend(structures.into_iter().map(|st| StructureSpec { file: structures_from.clone(), ..st }));
            let bars = app::progress::Bars::new(common.quiet || common.json);
            let inputs = app::PlanInputs {
                segmentation: &segmentation,
                kidney_segment: SegmentSelector::parse(&kidney_segment),
                tumor_file: tumor_file.as_deref(),
                tumor_segment: SegmentSelector::parse(&tumor_segment),
                surface_stl: surface.as_deref(),
                swab_csv: &swab,
                guess: &guess,
                truth: truth.as_deref(),
            };
            let s = app::plan(&inputs, config, &out, common.overwrite, &bars, &command_line)?;
            print_run(&s, common.json, common.quiet)
        }
        Command::Phantom { out, kidney_from, kidney_segment, tumor_shape, tumor_diameter, roughness, tumor_depth, swab_points, swab_noise, coverage, seed, overwrite, json } => {
            init_logging(json);
            let shape = match tumor_shape {
                ShapeArg::Ellipsoid => {
                    let d = match tumor_diameter.as_slice() {
                        [a] => [*a; 3],
                        [a, b] => [*a, *b, *b],
                        [a, b, c] => [*a, *b, *c],
                        _ => anyhow::bail!("--tumor-diameter takes 1 to 3 values"),
                    };
                    TumorShape::Ellipsoid { diameters_mm: d }
                }
                ShapeArg::Irregular => TumorShape::Irregular { diameter_mm: tumor_diameter[0], roughness },
            };
            if !tumor_diameter.iter().all(|d| *d > 0.0 && d.is_finite()) {
                anyhow::bail!("--tumor-diameter must be positive");
            }
            let inputs = app::PhantomInputs {
                kidney_from: kidney_from.as_deref().map(|p| (p, SegmentSelector::parse(&kidney_segment))),
                placement: TumorPlacement { shape, depth_mm: tumor_depth, site_direction: DEFAULT_EXPOSED_DIRECTION },
                swab: SwabOptions { n_points: swab_points, noise_sd_mm: swab_noise, coverage, ..Default::default() },
                seed,
                smoothing: Config::default().surface.smoothing_iterations,
            };
            let s = app::phantom(&inputs, &out, overwrite)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&s)?);
            } else {
                print!("{}", s.text());
            }
            Ok(())
        }
        Command::Bench { real, real_segment, outputs, export_peers, peer_members, common } => {
            init_logging(true);
            let config = common.config()?;
            if let Some(dir) = export_peers {
                let grid_mm = config.registration.ensemble_grid_mm.unwrap_or(1.0);
                let r = safemargin::bench::export_peers(config, real.as_deref().map(|p| (p, real_segment.as_str())), &dir, peer_members, grid_mm)?;
                println!("{}", serde_json::to_string_pretty(&r)?);
                return Ok(());
            }
            let r = safemargin::bench::run(config, real.as_deref().map(|p| (p, real_segment.as_str())), outputs)?;
            if common.json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                print!("{}", r.text(outputs));
            }
            Ok(())
        }
        Command::Bag { command } => {
            init_logging(false);
            match command {
                BagCommand::Make { out, case_seed, tool_offset_mm, wrist_tilt_deg, deformation_mm } => {
                    let reality = safemargin::ros::demo_bag::BagReality { tool_offset_mm, wrist_tilt_deg, deformation_mm };
                    let info = safemargin::ros::demo_bag::write_phantom_bag_with(&out, case_seed, &reality)?;
                    println!("wrote {} ({} messages: {})", out.display(), info.messages, info.topics.iter().map(|t| format!("{} {} ×{}", t.0, t.1, t.2)).collect::<Vec<_>>().join(", "));
                }
                BagCommand::Record { out, duration, topics } => {
                    let pairs: Vec<(String, String)> = topics
                        .iter()
                        .map(|t| t.split_once(':').map(|(a, b)| (a.to_string(), b.to_string())).ok_or_else(|| anyhow::anyhow!("topic '{t}' must be NAME:TYPE")))
                        .collect::<anyhow::Result<_>>()?;
                    let n = safemargin::ros::node::tools::record(&out, &pairs, std::time::Duration::from_secs_f64(duration)).map_err(anyhow::Error::msg)?;
                    println!("recorded {n} messages into {}", out.display());
                }
                BagCommand::Info { bag, json } => {
                    let (info, _) = safemargin::bag::read_bag(&bag)?;
                    if json {
                        println!("{}", serde_json::to_string_pretty(&info)?);
                    } else {
                        print!("{}", app::text::bag_info_text(&bag, &info));
                    }
                }
                BagCommand::Play { bag, rate, repeat, wait, for_secs, json } => loop {
                    let for_duration = match for_secs {
                        Some(s) if s.is_finite() && s > 0.0 => Some(std::time::Duration::from_secs_f64(s)),
                        Some(s) => anyhow::bail!("--for {s}: must be a positive number of seconds"),
                        None => None,
                    };
                    let n = safemargin::ros::node::tools::play(&bag, rate, std::time::Duration::from_secs_f64(wait), for_duration).map_err(anyhow::Error::msg)?;
                    if json {
                        println!("{}", serde_json::to_string(&n)?);
                    }
                    eprintln!("played {} poses and {} pedal messages ({} loops, {:.1} s) from {}", n.poses, n.joys, n.loops, n.seconds, bag.display());
                    if !repeat {
                        break;
                    }
                },
            }
            Ok(())
        }
        Command::Validate { command: Some(ValidateCommand::Merge { dirs, out, overwrite, json, profile }), .. } => {
            init_logging(json);
            let (r, p) = safemargin::validate::merge_into(&dirs, &out, overwrite)?;
            print_validate(&r, &p, json, profile)?;
            eprintln!("merged {} slices into {}", dirs.len(), out.display());
            validate_exit(&r)
        }
        Command::Validate { command: None, out, scenario, list_scenarios, quick, surgeries, registrations, nr_per_alpha, alphas, out_of_sample, swab_points, coverage, shard, profile, jobs, real_kidney, common } => {
            if list_scenarios {
                for sc in safemargin::validate::scenarios() {
                    println!("{:28} {} {}", sc.name, if sc.expect_kept { "[kept]  " } else { "[breaks]" }, sc.description);
                }
                return Ok(());
            }
            init_logging(common.json || common.quiet);
            let config = common.config()?;
            let request = app::ValidateRequest { quick, scenario, surgeries, registrations, nr_per_alpha, alphas, out_of_sample, swab_points, coverage, real_kidney };
            let bar = app::progress::Counter::new(common.quiet || common.json);
            let run = app::validate(&config, &request, shard, out, common.overwrite, jobs, &|done, total| bar.set(done, total))?;
            bar.finish();
            let (out, s) = (&run.out, &run.slice);
            if s.resumed > 0 {
                eprintln!("resumed {} finished surgeries from {}", s.resumed, out.join(safemargin::validate::journal::JOURNAL).display());
            }
            match &run.report {
                Some(r) => {
                    print_validate(r, &s.profile, common.json, profile)?;
                    if !common.json {
                        println!("wrote {}", out.display());
                    }
                    validate_exit(r)
                }
                None => {
                    if profile || !common.quiet {
                        for l in s.profile.lines() {
                            eprintln!("{l}");
                        }
                    }
                    eprintln!("shard {}: {} surgeries in {} (merge the slices with `safemargin validate merge DIR… --out OUT`)", s.shard, s.records.len(), out.display());
                    Ok(())
                }
            }
        }
        Command::Check { run_dir, ensemble, method, criterion, json } => {
            init_logging(json);
            let all = app::check_methods(&run_dir, &ensemble, method.methods(), criterion)?;
            if json {
                // Always an array, variable first.
                println!("{}", serde_json::to_string_pretty(&all)?);
            } else {
                for s in &all {
                    print!("{}", s.text());
                }
            }
            Ok(())
        }
    }
}

/// Print a validation report: JSON (without the per-surgery lists) or the text summary, and
/// the profile when asked (on stderr with JSON).
fn print_validate(r: &safemargin::validate::ValidateReport, p: &safemargin::validate::Profile, json: bool, profile: bool) -> anyhow::Result<()> {
    print!("{}", app::text::validate_text(r, json)?);
    if profile {
        for l in p.lines() {
            if json {
                eprintln!("{l}");
            } else {
                println!("{l}");
            }
        }
    }
    Ok(())
}

/// Exit 3 when a scenario expected to keep the promise has a refuted row.
fn validate_exit(r: &safemargin::validate::ValidateReport) -> anyhow::Result<()> {
    if r.failed {
        eprintln!("error: scenario {} was expected to keep the promise and a row is refuted (its 95 % interval lies above α)", r.scenario.name);
        return Err(anyhow::Error::new(Refuted));
    }
    Ok(())
}

/// `validate` ran and the promise was refuted where it should hold (exit code 3).
#[derive(Debug)]
struct Refuted;

impl std::fmt::Display for Refuted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("the promise was refuted")
    }
}

impl std::error::Error for Refuted {}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) if e.is::<Refuted>() => ExitCode::from(3),
        Err(e) => {
            eprintln!("error: {e}");
            for cause in e.chain().skip(1) {
                eprintln!("  caused by: {cause}");
            }
            ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use clap::CommandFactory;

    /// Every argument of every subcommand, with the subcommand path, that has no help text.
    fn undocumented(cmd: &clap::Command, path: &str, out: &mut Vec<String>) {
        for a in cmd.get_arguments() {
            let id = a.get_id().as_str();
            if id != "help" && id != "version" && a.get_help().is_none() && a.get_long_help().is_none() {
                out.push(format!("{path} {id}"));
            }
        }
        for sub in cmd.get_subcommands() {
            undocumented(sub, &format!("{path} {}", sub.get_name()), out);
        }
    }

    #[test]
    fn every_option_and_subcommand_has_help() {
        let cmd = super::Cli::command();
        cmd.clone().debug_assert();
        let mut missing = Vec::new();
        undocumented(&cmd, "safemargin", &mut missing);
        for sub in cmd.get_subcommands().flat_map(|s| std::iter::once(s).chain(s.get_subcommands())) {
            if sub.get_about().is_none() && sub.get_name() != "help" {
                missing.push(format!("subcommand {}", sub.get_name()));
            }
        }
        assert!(missing.is_empty(), "options without help: {missing:?}");
    }
}
