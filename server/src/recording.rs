//! A Rerun recording of a mission: a [`Recorder`] turns each step's [`RecordFrame`] (maps, drones,
//! series) into Rerun data, written to an `.rrd` file or kept in memory (the server's
//! `GET /api/missions/{id}/recording.rrd`), to replay a mission in the Rerun viewer (`rerun FILE.rrd`; `pip install rerun-sdk==0.36.3` ships the
//! viewer, and `rerun rrd verify FILE.rrd` checks a file without a display).
//!
//! ## Layout
//! Everything temporal is on the duration timeline `mission_time` (s since the mission start).
//!
//! - 2-D scene, in metres. Rerun's 2-D views draw y downwards, so the scene's coordinates are
//!   (x, −y): east in metres as they are, north negated so that north is up on screen.
//!   - `maps/clarity` (0..1), `maps/speed_estimate` (|û| in m/s), `maps/speed_error` (|û − u|, the
//!     magnitude of the wind-vector error, m/s), `maps/sigma` (posterior σ = √variance, m/s): RGB8
//!     images coloured by an approximate viridis map on a fixed scale (speed, error and σ from 0 to
//!     the first frame's maximum unless [`RecorderOptions`] fixes them; `maps/legend` states the
//!     scales). Row 0 is the northern row. Each carries a static transform (translation, scale) that
//!     lays its pixels onto the grid's cells, so images and the world share one space.
//!   - `world/domain` (outline) and `world/zones` (no-fly zones as outlines), static.
//!   - `world/drones`: points, one fixed colour per drone index, labelled by index (drones without
//!     a known position are left out).
//!   - `world/trails/<i>`: the last positions of drone i; `world/committed/<i>`: its committed
//!     trajectory; `world/nominal/<i>`: the last nominal plan gatekeeper rolled out.
//! - Time series: `series/mean_clarity`, `series/p5_clarity`, `series/min_clarity`, `series/rmse`,
//!   `series/rmse_speed`, `series/min_separation` (non-finite values, e.g. the RMSE
//!   before a truth is known, are not logged).
//!
//! A default blueprint lays the four maps out in a grid, each with the world drawn over it, beside
//! the time series.

use crate::api::NoFlyZone;
use crate::model::grid::Grid;
use rerun::blueprint::{Blueprint, ContainerLike, Horizontal, Spatial2DView, TimeSeriesView};
use rerun::blueprint::{TextDocumentView, Vertical};
use rerun::{
    Color, Image, LineStrips2D, Points2D, RecordingStream, RecordingStreamBuilder, Scalars,
    TextDocument, Transform3D,
};
use std::collections::VecDeque;
use std::path::Path;
use thiserror::Error;

pub use rerun::sink::MemorySinkStorage;

/// The timeline every frame is logged on (duration, seconds).
pub const TIMELINE: &str = "mission_time";

/// Why recording failed.
#[derive(Debug, Error)]
pub enum RecordError {
    #[error(transparent)]
    Stream(#[from] rerun::RecordingStreamError),
    #[error("flushing the recording: {0}")]
    Flush(#[from] rerun::sink::SinkFlushError),
    #[error("invalid application id {0:?}")]
    ApplicationId(String),
    #[error("the recorder needs a regular grid")]
    IrregularGrid,
    #[error("encoding the recording: {0}")]
    Encode(String),
}

/// A drone at a step, as the recording draws it.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DroneTrace {
    /// Where it is (m); `None` while unknown (not yet joined).
    pub position: Option<[f64; 2]>,
    /// Its committed trajectory's reference positions.
    pub committed: Vec<[f64; 2]>,
    /// The last nominal plan gatekeeper rolled out.
    pub nominal: Vec<[f64; 2]>,
}

/// The time series of a step; NaN where a value is not known.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SeriesPoint {
    pub mean_clarity: f64,
    pub p5_clarity: f64,
    pub min_clarity: f64,
    pub rmse: f64,
    pub rmse_speed: f64,
    pub min_separation: f64,
}

/// Everything recorded of one step.
#[derive(Debug, Clone, Copy)]
pub struct RecordFrame<'a> {
    /// Mission time (s).
    pub time_s: f64,
    pub grid: &'a Grid,
    pub clarity: &'a [f64],
    pub variance: &'a [f64],
    /// The estimate, one map per component; speeds are the norm over the components.
    pub mean: &'a [&'a [f64]],
    /// The truth on the grid, when known (simulated missions).
    pub truth: Option<&'a [&'a [f64]]>,
    pub drones: &'a [DroneTrace],
    pub zones: &'a [NoFlyZone],
    pub series: SeriesPoint,
}

/// The norm over components at cell `c` of `f(component, c)`.
fn norm_at(components: usize, c: usize, f: impl Fn(usize, usize) -> f64) -> f64 {
    (0..components).map(|k| f(k, c).powi(2)).sum::<f64>().sqrt()
}

/// RMSE of the speed (the norm over components) of `mean` against `truth`, over the cells.
pub fn rmse_speed(mean: &[&[f64]], truth: &[&[f64]]) -> f64 {
    let cells = mean.first().map_or(0, |m| m.len());
    let sum: f64 = (0..cells)
        .map(|c| {
            let (m, t) = (
                norm_at(mean.len(), c, |i, c| mean[i][c]),
                norm_at(truth.len(), c, |i, c| truth[i][c]),
            );
            (m - t).powi(2)
        })
        .sum();
    (sum / cells as f64).sqrt()
}

/// The smallest distance between two known positions (m; ∞ for fewer than two).
pub fn min_separation(drones: &[DroneTrace]) -> f64 {
    let known: Vec<[f64; 2]> = drones.iter().filter_map(|d| d.position).collect();
    let mut best = f64::INFINITY;
    for (i, a) in known.iter().enumerate() {
        for b in &known[i + 1..] {
            best = best.min(((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt());
        }
    }
    best
}

/// What and how often to record.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RecorderOptions {
    /// Log the map images every `every` frames (the first and every `every`-th after it); 1 logs
    /// them every frame. Drones and series are logged every frame.
    pub every: usize,
    /// Positions kept in each drone's trail.
    pub trail: usize,
    /// Top of the colour scales (m/s) of the speed estimate, the speed error and σ; `None` takes
    /// the first frame's true maximum speed (for both speed maps) and its maximum σ (the prior's).
    pub speed_max: Option<f64>,
    pub error_max: Option<f64>,
    pub sigma_max: Option<f64>,
}

impl Default for RecorderOptions {
    fn default() -> Self {
        Self {
            every: 1,
            trail: 60,
            speed_max: None,
            error_max: None,
            sigma_max: None,
        }
    }
}

/// Writes a mission's frames to a Rerun stream as it goes; see the module docs for the layout.
pub struct Recorder {
    stream: RecordingStream,
    options: RecorderOptions,
    /// Colour-scale tops (speed, error, σ), fixed at the first frame.
    scales: Option<[f64; 3]>,
    trails: Vec<VecDeque<[f32; 2]>>,
    frames: usize,
    /// Scratch: per-cell values and the RGB image being built.
    values: Vec<f64>,
    rgb: Vec<u8>,
    lut: Box<[[u8; 3]; 256]>,
}

impl std::fmt::Debug for Recorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recorder")
            .field("options", &self.options)
            .field("frames", &self.frames)
            .finish_non_exhaustive()
    }
}

/// The map entities, in the order of the blueprint's grid.
const MAPS: [&str; 4] = [
    "maps/clarity",
    "maps/speed_estimate",
    "maps/speed_error",
    "maps/sigma",
];

/// Drone colours by index (Tableau 10), repeating past ten.
const DRONE_COLOURS: [[u8; 3]; 10] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
    [188, 189, 34],
    [23, 190, 207],
];

fn drone_colour(i: usize, alpha: u8) -> Color {
    let [r, g, b] = DRONE_COLOURS[i % DRONE_COLOURS.len()];
    Color::from_unmultiplied_rgba(r, g, b, alpha)
}

/// A point of the 2-D scene: x east, −y (north up on Rerun's y-down 2-D views).
fn scene(p: [f64; 2]) -> [f32; 2] {
    [p[0] as f32, -p[1] as f32]
}

impl Recorder {
    /// A recorder writing to the file `path` (conventionally `.rrd`), with default options.
    pub fn create(path: &Path, application_id: &str) -> Result<Self, RecordError> {
        Self::with_options(path, application_id, RecorderOptions::default())
    }

    pub fn with_options(
        path: &Path,
        application_id: &str,
        options: RecorderOptions,
    ) -> Result<Self, RecordError> {
        let stream = builder(application_id)?.save(path)?;
        Ok(Self::new(stream, options))
    }

    /// A recorder kept in memory; [`MemorySinkStorage::drain_as_bytes`] gives the `.rrd` bytes after
    /// [`Recorder::finish`].
    pub fn in_memory(
        application_id: &str,
        options: RecorderOptions,
    ) -> Result<(Self, MemorySinkStorage), RecordError> {
        let (stream, storage) = builder(application_id)?.memory()?;
        Ok((Self::new(stream, options), storage))
    }

    fn new(stream: RecordingStream, options: RecorderOptions) -> Self {
        Self {
            stream,
            options: RecorderOptions {
                every: options.every.max(1),
                ..options
            },
            scales: None,
            trails: Vec::new(),
            frames: 0,
            values: Vec::new(),
            rgb: Vec::new(),
            lut: Box::new(viridis_lut()),
        }
    }

    /// Frames recorded so far.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Flushes everything logged to the file and closes it. Dropping the recorder also flushes, but
    /// reports no error.
    pub fn finish(self) -> Result<(), RecordError> {
        self.stream.flush_blocking()?;
        Ok(())
    }

    /// Records one frame.
    pub fn record(&mut self, frame: &RecordFrame<'_>) -> Result<(), RecordError> {
        let shape = frame
            .grid
            .regular_shape()
            .ok_or(RecordError::IrregularGrid)?;
        if self.frames == 0 {
            self.log_static(frame)?;
        }
        self.stream.set_duration_secs(TIMELINE, frame.time_s);

        if self.frames.is_multiple_of(self.options.every) {
            let [speed_max, error_max, sigma_max] = self.scales.unwrap_or([1.0; 3]);
            let mean = frame.mean;
            let comps = mean.len();
            let (nx, ny) = (shape.nx, shape.ny);
            let maps: [(&str, f64); 4] = [
                (MAPS[0], 1.0),
                (MAPS[1], speed_max),
                (MAPS[2], error_max),
                (MAPS[3], sigma_max),
            ];
            for (k, (entity, top)) in maps.into_iter().enumerate() {
                self.values.clear();
                match (k, frame.truth) {
                    (0, _) => self.values.extend_from_slice(frame.clarity),
                    (1, _) => self.values.extend(
                        (0..frame.clarity.len()).map(|c| norm_at(comps, c, |i, c| mean[i][c])),
                    ),
                    (2, Some(truth)) => self.values.extend(
                        (0..frame.clarity.len())
                            .map(|c| norm_at(comps, c, |i, c| mean[i][c] - truth[i][c])),
                    ),
                    // No truth, no error map at this step.
                    (2, None) => continue,
                    _ => self
                        .values
                        .extend(frame.variance.iter().map(|v| v.max(0.0).sqrt())),
                }
                colour_image(&self.values, nx, ny, top, &self.lut, &mut self.rgb);
                self.stream.log(
                    entity,
                    &Image::from_rgb24(self.rgb.clone(), [nx as u32, ny as u32]),
                )?;
            }
        }

        let rec = &self.stream;
        let n = frame.drones.len();
        self.trails.resize_with(n, VecDeque::new);
        let known: Vec<(usize, [f32; 2])> = frame
            .drones
            .iter()
            .enumerate()
            .filter_map(|(i, d)| d.position.map(|p| (i, scene(p))))
            .collect();
        let [w, h] = frame.grid.domain().size();
        let radius = (w.max(h) / 250.0) as f32;
        rec.log(
            "world/drones",
            &Points2D::new(known.iter().map(|(_, p)| *p))
                .with_colors(known.iter().map(|(i, _)| drone_colour(*i, 255)))
                .with_radii([radius])
                .with_labels(known.iter().map(|(i, _)| i.to_string())),
        )?;
        for (i, (d, trail)) in frame.drones.iter().zip(&mut self.trails).enumerate() {
            if let Some(p) = d.position {
                trail.push_back(scene(p));
            }
            while trail.len() > self.options.trail.max(1) {
                trail.pop_front();
            }
            let line = |points: Vec<[f32; 2]>, alpha: u8, width: f32| {
                let strips = (points.len() >= 2).then_some(points);
                LineStrips2D::new(strips)
                    .with_colors([drone_colour(i, alpha)])
                    .with_radii([width])
            };
            rec.log(
                format!("world/trails/{i}"),
                &line(trail.iter().copied().collect(), 160, 0.25 * radius),
            )?;
            rec.log(
                format!("world/committed/{i}"),
                &line(
                    d.committed.iter().map(|p| scene(*p)).collect(),
                    255,
                    0.4 * radius,
                ),
            )?;
            rec.log(
                format!("world/nominal/{i}"),
                &line(
                    d.nominal.iter().map(|p| scene(*p)).collect(),
                    110,
                    0.2 * radius,
                ),
            )?;
        }

        let r = frame.series;
        for (name, value) in [
            ("series/mean_clarity", r.mean_clarity),
            ("series/p5_clarity", r.p5_clarity),
            ("series/min_clarity", r.min_clarity),
            ("series/rmse", r.rmse),
            ("series/rmse_speed", r.rmse_speed),
            ("series/min_separation", r.min_separation),
        ] {
            if value.is_finite() {
                rec.log(name, &Scalars::single(value))?;
            }
        }
        self.frames += 1;
        Ok(())
    }

    /// The first frame's static data: map placement, domain outline, zones, colour scales.
    fn log_static(&mut self, frame: &RecordFrame<'_>) -> Result<(), RecordError> {
        let rec = &self.stream;
        let shape = frame
            .grid
            .regular_shape()
            .ok_or(RecordError::IrregularGrid)?;
        let [x0, y0] = frame.grid.domain().origin();
        let [w, h] = frame.grid.domain().size();
        // Image pixel (i, r) spans [i, i+1] × [r, r+1]; row 0 is the north edge, at scene y = −(y0 + h).
        let placement = Transform3D::from_translation_scale(
            [x0 as f32, -(y0 + h) as f32, 0.0],
            [shape.dx as f32, shape.dy as f32, 1.0],
        );
        for entity in MAPS {
            rec.log_static(entity, &placement)?;
        }
        let corners = [
            [x0, y0],
            [x0 + w, y0],
            [x0 + w, y0 + h],
            [x0, y0 + h],
            [x0, y0],
        ];
        let outline: Vec<[f32; 2]> = corners.iter().map(|p| scene(*p)).collect();
        let line_width = (w.max(h) / 1500.0) as f32;
        rec.log_static(
            "world/domain",
            &LineStrips2D::new([outline])
                .with_colors([Color::from_rgb(230, 230, 230)])
                .with_radii([line_width]),
        )?;
        let circles: Vec<Vec<[f32; 2]>> = frame
            .zones
            .iter()
            .map(|z| match z {
                NoFlyZone::Circle { center, radius_m } => (0..=64)
                    .map(|k| {
                        let a = std::f64::consts::TAU * k as f64 / 64.0;
                        scene([
                            center[0] + radius_m * a.cos(),
                            center[1] + radius_m * a.sin(),
                        ])
                    })
                    .collect(),
                NoFlyZone::Polygon { vertices } => vertices
                    .iter()
                    .chain(vertices.first())
                    .map(|p| scene(*p))
                    .collect(),
            })
            .collect();
        rec.log_static(
            "world/zones",
            &LineStrips2D::new(circles)
                .with_colors([Color::from_rgb(240, 60, 60)])
                .with_radii([2.0 * line_width]),
        )?;

        let finite_max =
            |it: &mut dyn Iterator<Item = f64>| it.filter(|v| v.is_finite()).fold(0.0, f64::max);
        // The speed scale from the truth when known, else from the estimate.
        let field = frame.truth.unwrap_or(frame.mean);
        let speed = self.options.speed_max.unwrap_or_else(|| {
            finite_max(
                &mut (0..frame.clarity.len()).map(|c| norm_at(field.len(), c, |i, c| field[i][c])),
            )
        });
        let error = self.options.error_max.unwrap_or(speed);
        let sigma = self
            .options
            .sigma_max
            .unwrap_or_else(|| finite_max(&mut frame.variance.iter().map(|v| v.max(0.0).sqrt())));
        // A zero top (a calm first frame) would colour everything as the top; fall back to 1 m/s.
        let top = |v: f64| if v > 0.0 { v } else { 1.0 };
        let scales = [top(speed), top(error), top(sigma)];
        self.scales = Some(scales);
        rec.log_static(
            "maps/legend",
            &TextDocument::from_markdown(format!(
                "Colour scales (viridis, dark → bright; NaN black):\n\n\
                 - clarity: 0 → 1\n\
                 - speed estimate |û|: 0 → {:.2} m/s\n\
                 - speed error |û − u|: 0 → {:.2} m/s\n\
                 - σ: 0 → {:.2} m/s\n\n\
                 Scene: x east (m), −y north (m), north up.",
                scales[0], scales[1], scales[2]
            )),
        )?;
        Ok(())
    }
}

/// A stream builder with the application id and the default blueprint.
fn builder(application_id: &str) -> Result<RecordingStreamBuilder, RecordError> {
    let app = rerun::ApplicationId::try_new(application_id)
        .map_err(|_| RecordError::ApplicationId(application_id.to_owned()))?;
    Ok(RecordingStreamBuilder::new(app).with_default_blueprint(blueprint()))
}

/// The viewer's default layout: the four maps with the world over each, the series beside them.
fn blueprint() -> Blueprint {
    let map_view = |entity: &str, name: &str| -> ContainerLike {
        Spatial2DView::new(name)
            .with_origin("/")
            .with_contents([format!("/{entity}"), "/world/**".to_string()])
            .into()
    };
    let maps = rerun::blueprint::Grid::new([
        map_view(MAPS[0], "clarity"),
        map_view(MAPS[1], "speed estimate"),
        map_view(MAPS[2], "speed error"),
        map_view(MAPS[3], "sigma"),
    ]);
    let series = |name: &str, entities: &[&str]| -> ContainerLike {
        TimeSeriesView::new(name)
            .with_origin("/series")
            .with_contents(entities.iter().map(|e| format!("/series/{e}")))
            .into()
    };
    let side = Vertical::new([
        series("clarity", &["mean_clarity", "p5_clarity", "min_clarity"]),
        series("RMSE (m/s)", &["rmse", "rmse_speed"]),
        series("min separation (m)", &["min_separation"]),
        TextDocumentView::new("colour scales")
            .with_origin("/maps/legend")
            .into(),
    ]);
    Blueprint::new(Horizontal::new([maps.into(), side.into()]).with_column_shares([2.0, 1.0]))
}

/// Colours `values` (row-major on an nx × ny grid, x fastest, row 0 south) on 0..`top` into an RGB8
/// image whose row 0 is the north row. Non-finite values are black.
fn colour_image(
    values: &[f64],
    nx: usize,
    ny: usize,
    top: f64,
    lut: &[[u8; 3]; 256],
    out: &mut Vec<u8>,
) {
    out.clear();
    out.reserve(3 * nx * ny);
    for r in 0..ny {
        let row = &values[(ny - 1 - r) * nx..(ny - r) * nx];
        for &v in row {
            let rgb = if v.is_finite() {
                let s = (v / top).clamp(0.0, 1.0);
                lut[(s * 255.0).round() as usize]
            } else {
                [0, 0, 0]
            };
            out.extend_from_slice(&rgb);
        }
    }
}

/// Viridis at nine evenly spaced control points, linearly interpolated into 256 entries.
fn viridis_lut() -> [[u8; 3]; 256] {
    const STOPS: [[f64; 3]; 9] = [
        [68.0, 1.0, 84.0],
        [71.0, 44.0, 122.0],
        [59.0, 81.0, 139.0],
        [44.0, 113.0, 142.0],
        [33.0, 144.0, 141.0],
        [39.0, 173.0, 129.0],
        [92.0, 200.0, 99.0],
        [170.0, 220.0, 50.0],
        [253.0, 231.0, 37.0],
    ];
    let mut lut = [[0u8; 3]; 256];
    for (k, entry) in lut.iter_mut().enumerate() {
        let s = k as f64 / 255.0 * (STOPS.len() - 1) as f64;
        let i = (s.floor() as usize).min(STOPS.len() - 2);
        let f = s - i as f64;
        for c in 0..3 {
            entry[c] = (STOPS[i][c] + f * (STOPS[i + 1][c] - STOPS[i][c])).round() as u8;
        }
    }
    lut
}
