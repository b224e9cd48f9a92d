//! The CF netCDF-3 wind reader, the shipped dataset, trilinear interpolation and placement.

use std::path::PathBuf;

use clarity_server::thesis;
use clarity_sim::wind::{GriddedWind, WindDataset, WindError, WindField, blizzard_1996_path};
use netcdf3::{DataSet, FileWriter, Version};

/// What a test file holds: wind variables (name, standard_name, units, fill) on (time, y, x).
struct Spec {
    dims: [&'static str; 3],
    coord_units: [&'static str; 3],
    u: (&'static str, Option<&'static str>, &'static str),
    v: (&'static str, Option<&'static str>, &'static str),
    fill: Option<f32>,
    times: Vec<f64>,
    ys: Vec<f64>,
    xs: Vec<f64>,
    /// The value of each component at (t, y, x) in the file's units.
    field: fn(usize, f64, f64, f64) -> f32,
}

fn linear(c: usize, t: f64, y: f64, x: f64) -> f32 {
    if c == 0 {
        (1.0 + 0.002 * x - 0.001 * y + 0.5 * t) as f32
    } else {
        (-2.0 + 0.0005 * x + 0.003 * y - 0.25 * t) as f32
    }
}

fn base() -> Spec {
    Spec {
        dims: ["time", "y", "x"],
        coord_units: ["hours since 2000-01-01 00:00:00", "m", "m"],
        u: ("u", Some("eastward_wind"), "m s-1"),
        v: ("v", Some("northward_wind"), "m s-1"),
        fill: None,
        times: vec![0.0, 1.0, 2.5, 4.0],
        ys: vec![0.0, 1000.0, 2500.0],
        xs: vec![0.0, 1000.0, 2000.0, 3500.0],
        field: linear,
    }
}

fn write(name: &str, spec: &Spec) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("wind-files");
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(format!("{name}.nc"));
    let _ = std::fs::remove_file(&path);
    let mut ds = DataSet::new();
    let lens = [spec.times.len(), spec.ys.len(), spec.xs.len()];
    for (d, n) in spec.dims.iter().zip(lens) {
        ds.add_fixed_dim(*d, n).unwrap();
    }
    // Coordinates in file order (time, then the two spatial dims as named).
    for (d, u) in spec.dims.iter().zip(spec.coord_units) {
        ds.add_var_f64(d, &[*d]).unwrap();
        ds.add_var_attr_string(d, "units", u).unwrap();
    }
    for (name, standard, units) in [spec.u, spec.v] {
        ds.add_var_f32(name, &spec.dims).unwrap();
        if let Some(s) = standard {
            ds.add_var_attr_string(name, "standard_name", s).unwrap();
        }
        ds.add_var_attr_string(name, "units", units).unwrap();
        if let Some(f) = spec.fill {
            ds.add_var_attr_f32(name, "_FillValue", vec![f]).unwrap();
        }
    }
    let mut w = FileWriter::create_new(&path).unwrap();
    w.set_def(&ds, Version::Classic, 0).unwrap();
    w.write_var_f64(spec.dims[0], &spec.times).unwrap();
    w.write_var_f64(spec.dims[1], &spec.ys).unwrap();
    w.write_var_f64(spec.dims[2], &spec.xs).unwrap();
    for (c, (name, _, _)) in [spec.u, spec.v].into_iter().enumerate() {
        let mut data = Vec::new();
        for &t in &spec.times {
            for &y in &spec.ys {
                for &x in &spec.xs {
                    data.push((spec.field)(c, t, y, x));
                }
            }
        }
        w.write_var_f32(name, &data).unwrap();
    }
    w.close().unwrap();
    path
}

#[test]
fn shipped_blizzard_dataset_reads_with_plausible_winds() {
    let d = WindDataset::open(blizzard_1996_path()).unwrap();
    assert_eq!((d.times.len(), d.y.len(), d.x.len()), (62, 33, 22));
    assert_eq!(d.u.len(), 62 * 33 * 22);
    // 6-hourly, in seconds since 1996-01-05 00:00.
    assert_eq!(d.times[1] - d.times[0], 6.0 * 3600.0);
    let speeds: Vec<f64> =
        d.u.iter()
            .zip(&d.v)
            .map(|(u, v)| (*u as f64).hypot(*v as f64))
            .collect();
    let max = speeds.iter().cloned().fold(0.0, f64::max);
    let mean = speeds.iter().sum::<f64>() / speeds.len() as f64;
    assert!(max < 60.0 && max > 10.0, "max surface wind {max} m/s");
    assert!(mean > 2.0 && mean < 15.0, "mean surface wind {mean} m/s");
    // 2.5° of longitude at the centre latitude is ~200 km.
    let dx = d.x[1] - d.x[0];
    assert!((150e3..260e3).contains(&dx), "{dx}");
}

#[test]
fn trilinear_interpolation_reproduces_a_linear_field_exactly() {
    let path = write("linear", &base());
    let d = WindDataset::open(&path).unwrap();
    for &(t_h, y, x) in &[
        (0.3, 10.0, 20.0),
        (3.9, 2400.0, 3400.0),
        (1.7, 1234.5, 2999.0),
        (2.5, 1000.0, 1000.0),
    ] {
        let w = d.sample(t_h * 3600.0, [x, y]);
        let (u, v) = (linear(0, t_h, y, x) as f64, linear(1, t_h, y, x) as f64);
        assert!(
            (w[0] - u).abs() < 1e-4 && (w[1] - v).abs() < 1e-4,
            "{w:?} vs ({u}, {v})"
        );
    }
    // Outside the data the value is clamped to the nearest edge.
    assert_eq!(d.sample(-100.0, [-5.0, -5.0]), d.sample(0.0, [0.0, 0.0]));
}

#[test]
fn variables_are_found_by_name_when_standard_name_is_absent_and_knots_are_converted() {
    let mut spec = base();
    spec.u = ("U", None, "knots");
    spec.v = ("V", None, "knots");
    let d = WindDataset::open(write("by-name-knots", &spec)).unwrap();
    let w = d.sample(0.0, [0.0, 0.0]);
    assert!((w[0] - 1852.0 / 3600.0).abs() < 1e-6, "{w:?}");
}

#[test]
fn bad_files_are_refused_with_errors_that_say_what_is_wrong() {
    let mut spec = base();
    spec.u = ("speed", None, "m s-1");
    let e = WindDataset::open(write("no-u", &spec)).unwrap_err();
    assert!(matches!(e, WindError::Missing { .. }), "{e}");

    let mut spec = base();
    spec.v = ("v", Some("northward_wind"), "K");
    let e = WindDataset::open(write("bad-units", &spec)).unwrap_err();
    assert!(e.to_string().contains("\"K\""), "{e}");

    let mut spec = base();
    spec.fill = Some(-9999.0);
    spec.field = |c, t, y, x| {
        if t == 2.5 && y == 1000.0 && c == 1 {
            -9999.0
        } else {
            linear(c, t, y, x)
        }
    };
    let e = WindDataset::open(write("fill", &spec)).unwrap_err();
    assert!(
        matches!(e, WindError::MissingValue { .. }) && e.to_string().contains("variable v"),
        "{e}"
    );

    let mut spec = base();
    spec.field = |c, t, y, x| {
        if t == 1.0 && c == 0 {
            f32::NAN
        } else {
            linear(c, t, y, x)
        }
    };
    assert!(matches!(
        WindDataset::open(write("nan", &spec)).unwrap_err(),
        WindError::MissingValue { .. }
    ));

    let mut spec = base();
    spec.xs = vec![0.0, 1000.0, 900.0, 3500.0];
    let e = WindDataset::open(write("non-monotonic", &spec)).unwrap_err();
    assert!(
        matches!(e, WindError::NotMonotonic { ref coord } if coord == "x"),
        "{e}"
    );

    let mut spec = base();
    spec.dims = ["time", "x", "y"];
    assert!(matches!(
        WindDataset::open(write("swapped", &spec)).unwrap_err(),
        WindError::Dimensions { .. }
    ));

    let mut spec = base();
    spec.coord_units[0] = "fortnights since 2000-01-01";
    assert!(matches!(
        WindDataset::open(write("bad-time", &spec)).unwrap_err(),
        WindError::Units { .. }
    ));

    let e = WindDataset::open("/nonexistent/wind.nc").unwrap_err();
    assert!(matches!(e, WindError::Read { .. }), "{e}");
}

#[test]
fn placement_lays_a_stretch_of_the_storm_onto_the_thesis_mission() {
    let d = WindDataset::open(blizzard_1996_path()).unwrap();
    let centre = [
        0.5 * (d.x[0] + d.x[d.x.len() - 1]),
        0.5 * (d.y[0] + d.y[d.y.len() - 1]),
    ];
    let domain = thesis::domain();
    let w = GriddedWind::centred(
        d.clone(),
        centre,
        100.0,
        24.0 * 3600.0,
        24.0,
        domain,
        7200.0,
    )
    .unwrap();
    // Mission time 1 h = data time 24 h + 24 h; the mission's centre reads the data's centre.
    let got = w.wind(3600.0, [6350.0, 3150.0]);
    let want = d.sample(48.0 * 3600.0, centre);
    assert!(
        (got[0] - want[0]).abs() < 1e-9 && (got[1] - want[1]).abs() < 1e-9,
        "{got:?} vs {want:?}"
    );
    // A window wider than the data, or a mission longer than the data, is refused.
    assert!(matches!(
        GriddedWind::centred(d.clone(), centre, 1000.0, 0.0, 24.0, domain, 7200.0).unwrap_err(),
        WindError::OutsideData {
            what: "x extent",
            ..
        }
    ));
    assert!(matches!(
        GriddedWind::centred(d.clone(), centre, 100.0, 0.0, 500.0, domain, 7200.0).unwrap_err(),
        WindError::OutsideData {
            what: "time span",
            ..
        }
    ));
    assert!(GriddedWind::centred(d, centre, f64::NAN, 0.0, 24.0, domain, 7200.0).is_err());
}
