//! `run --data FILE` flies any CF netCDF-3 wind file. Without `--spatial-scale` and
//! `--time-scale` a placement that fits the file is chosen and said; a given one that does not
//! fit is refused with the largest scales that would.

use std::path::PathBuf;
use std::process::Command;

use clarity_sim::scenario::{DEMO_PLACEMENT, DataPlacement, Misfit, Scenario};
use clarity_sim::wind::WindDataset;
use netcdf3::{DataSet, FileWriter, Version};

/// A wind file much smaller than the 1996 storm: 20 × 10 km, 6 hourly steps after the first (so
/// neither the demo's spatial scale, 340, nor its start, 24 h, fits), as `name`-PID.nc (one per
/// test and process: tests run at once).
fn small_file(name: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("any-wind-file");
    std::fs::create_dir_all(&dir).unwrap();
    // The process id too: two runs of this suite at once (a shared target dir) write their own.
    let path = dir.join(format!("{name}-{}.nc", std::process::id()));
    let _ = std::fs::remove_file(&path);
    let times: Vec<f64> = (0..7).map(f64::from).collect();
    let ys: Vec<f64> = (0..12).map(|j| f64::from(j) * 10_000.0 / 11.0).collect();
    let xs: Vec<f64> = (0..16).map(|i| f64::from(i) * 20_000.0 / 15.0).collect();
    let mut ds = DataSet::new();
    for (d, n) in [("time", times.len()), ("y", ys.len()), ("x", xs.len())] {
        ds.add_fixed_dim(d, n).unwrap();
    }
    for (d, units) in [
        ("time", "hours since 2020-03-01 00:00:00"),
        ("y", "m"),
        ("x", "m"),
    ] {
        ds.add_var_f64(d, &[d]).unwrap();
        ds.add_var_attr_string(d, "units", units).unwrap();
    }
    for (name, standard) in [("u", "eastward_wind"), ("v", "northward_wind")] {
        ds.add_var_f32(name, &["time", "y", "x"]).unwrap();
        ds.add_var_attr_string(name, "standard_name", standard)
            .unwrap();
        ds.add_var_attr_string(name, "units", "m s-1").unwrap();
    }
    let mut w = FileWriter::create_new(&path).unwrap();
    w.set_def(&ds, Version::Classic, 0).unwrap();
    w.write_var_f64("time", &times).unwrap();
    w.write_var_f64("y", &ys).unwrap();
    w.write_var_f64("x", &xs).unwrap();
    for c in 0..2 {
        let mut data = Vec::new();
        for &t in &times {
            for &y in &ys {
                for &x in &xs {
                    let (a, b) = (x / 5_000.0 + t / 3.0, y / 4_000.0 - t / 5.0);
                    data.push(if c == 0 {
                        (3.0 + 2.0 * a.sin() + b.cos()) as f32
                    } else {
                        (-1.0 + a.cos() - 1.5 * b.sin()) as f32
                    });
                }
            }
        }
        w.write_var_f32(["u", "v"][c], &data).unwrap();
    }
    w.close().unwrap();
    path
}

#[test]
fn a_file_of_another_extent_gets_the_largest_placement_that_fits_and_says_so() {
    let path = small_file("placement");
    let data = WindDataset::open(&path).unwrap();
    let domain = Scenario::thesis().domain;
    let duration = 7200.0;
    assert!(
        DEMO_PLACEMENT
            .check(&data, &path, &domain, duration)
            .is_err()
    );

    let (p, said) = DataPlacement::fitting(&data, &domain, duration, None, None, None);
    // The domain (12.7 × 6.3 km) spans the data's whole width (20 km); the mission plays the data
    // from its first step to its last (6 h in 2 h).
    assert!(
        (p.spatial_scale - 20_000.0 / clarity_server::thesis::WIDTH_M).abs() < 1e-6,
        "{p:?}"
    );
    assert_eq!(p.start_s, 0.0);
    assert!((p.time_scale - 3.0).abs() < 1e-6, "{p:?}");
    p.check(&data, &path, &domain, duration).unwrap();
    assert!(
        said.contains("spatial scale 1.575 (the largest that fits")
            && said.contains("start 0 h (the data's first step)")
            && said.contains("time scale 3.000 (the largest that fits"),
        "{said}"
    );
    // The truth is then built without complaint.
    let mut s = Scenario::from_opened(&path, Some(&data), p, None, "small").unwrap();
    s.duration = duration;
    assert!(s.wind(duration, 1).is_ok());

    // A short mission still plays the data at the demo's pace.
    let (p, said) = DataPlacement::fitting(&data, &domain, 600.0, None, None, None);
    assert_eq!((p.time_scale, p.start_s), (DEMO_PLACEMENT.time_scale, 0.0));
    assert!(said.contains("time scale 4.6 (the demo's)"), "{said}");

    // Given factors are kept, and a misfit names the largest that would fit.
    let (p, _) = DataPlacement::fitting(&data, &domain, duration, Some(2.0), None, None);
    match p.check(&data, &path, &domain, duration).unwrap_err() {
        Misfit::Spatial { largest, .. } => assert_eq!(largest, 1.574),
        other => panic!("{other}"),
    }
    let (p, _) = DataPlacement::fitting(&data, &domain, duration, None, Some(10.0), None);
    let e = p.check(&data, &path, &domain, duration).unwrap_err();
    assert!(
        matches!(e, Misfit::Time { largest, .. } if largest == 3.0),
        "{e}"
    );
    let (p, _) = DataPlacement::fitting(&data, &domain, duration, None, None, Some(3.0 * 3600.0));
    assert_eq!(p.time_scale, (3.0 * 3600.0) / duration * (1.0 - 1e-9));
}

#[test]
fn run_flies_a_file_of_another_extent_out_of_the_box() {
    let path = small_file("small");
    let out = Command::new(env!("CARGO_BIN_EXE_clarity-sim"))
        .args(["run", "--data", path.to_str().unwrap()])
        .args(["--agents", "1", "--duration", "30", "--quiet"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(
        stderr.contains(&format!(
            "placement of {}: spatial scale 1.575",
            path.display()
        )),
        "{stderr}"
    );
    assert!(
        String::from_utf8_lossy(&out.stdout).contains("direct x1 on small"),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );

    let out = Command::new(env!("CARGO_BIN_EXE_clarity-sim"))
        .args([
            "run",
            "--data",
            path.to_str().unwrap(),
            "--spatial-scale",
            "2",
        ])
        .args(["--agents", "1", "--duration", "30", "--quiet"])
        .env("RUST_BACKTRACE", "1")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("spatial scale 2 does not fit")
            && stderr.contains("the largest spatial scale that fits is 1.574")
            && !stderr.contains("backtrace"),
        "{stderr}"
    );
}
