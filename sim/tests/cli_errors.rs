//! A user's mistake on the `clarity-sim` command line is one line that names the file,
//! option or value, exit code 1, and never a stack backtrace, even with RUST_BACKTRACE set.

use std::path::PathBuf;
use std::process::Command;

use clarity_sim::wind::blizzard_1996_path;

/// Runs `clarity-sim args` with RUST_BACKTRACE=1, expects it to fail with exit code 1 (a refusal,
/// not clap's 2 for an unparsable command line) and returns its stderr.
fn refused(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_clarity-sim"))
        .args(args)
        .env("RUST_BACKTRACE", "1")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(out.status.code(), Some(1), "{args:?}: {stderr}");
    assert!(
        !stderr.to_lowercase().contains("backtrace"),
        "{args:?}: {stderr}"
    );
    let errors = stderr.lines().filter(|l| l.starts_with("error: ")).count();
    assert_eq!(errors, 1, "{args:?}: one error line expected: {stderr}");
    stderr
}

fn assert_says(stderr: &str, pieces: &[&str]) {
    for p in pieces {
        assert!(stderr.contains(p), "{p:?} not in {stderr}");
    }
}

fn scratch(name: &str, bytes: &[u8]) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("cli-errors");
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(name);
    std::fs::write(&path, bytes).unwrap();
    path
}

#[test]
fn a_file_that_is_not_netcdf_is_named_as_such_without_a_dump_of_its_bytes() {
    let passwd = scratch("passwd", b"root:x:0:0:root:/root:/bin/bash\n");
    let p = passwd.to_str().unwrap();
    for args in [vec!["run", "--data", p], vec!["fit-kernel", p]] {
        let stderr = refused(&args);
        assert_says(&stderr, &[p, "not a netCDF-3 file"]);
        assert!(
            !stderr.contains("ParseHeader") && !stderr.contains("invalid_bytes"),
            "{stderr}"
        );
    }
    let hdf5 = scratch("wind4.nc", b"\x89HDF\r\n\x1a\n\0\0\0\0");
    let stderr = refused(&["run", "--data", hdf5.to_str().unwrap()]);
    assert_says(&stderr, &["netCDF-4 (HDF5)", "nccopy -k classic"]);
    let empty = scratch("empty.nc", b"");
    assert_says(
        &refused(&["fit-kernel", empty.to_str().unwrap()]),
        &["empty"],
    );
    let folder = std::env::temp_dir();
    assert_says(
        &refused(&["run", "--data", folder.to_str().unwrap()]),
        &["is a folder"],
    );
}

#[test]
fn a_missing_file_is_named() {
    let missing = "/nonexistent-clarity-dir/wind.nc";
    for args in [vec!["run", "--data", missing], vec!["fit-kernel", missing]] {
        let stderr = refused(&args);
        assert_says(&stderr, &[missing, "no such file"]);
        assert!(!stderr.contains("IOErrorKind"), "{stderr}");
    }
    let blizzard = blizzard_1996_path();
    let stderr = refused(&[
        "run",
        "--data",
        blizzard.to_str().unwrap(),
        "--model",
        "/nonexistent-clarity-dir/model.json",
    ]);
    assert_says(
        &stderr,
        &["/nonexistent-clarity-dir/model.json", "field model"],
    );
    let stderr = refused(&["feasibility", "/nonexistent-clarity-dir/spec.json"]);
    assert_says(&stderr, &["/nonexistent-clarity-dir/spec.json"]);
}

#[test]
fn negative_numbers_reach_the_range_checks_that_name_the_option() {
    let blizzard = blizzard_1996_path();
    let b = blizzard.to_str().unwrap();
    for (args, says) in [
        (
            vec!["run", "--duration", "-5"],
            "--duration must be a positive number of seconds, got -5",
        ),
        (
            vec!["compare", "--duration", "-5"],
            "--duration must be a positive number of seconds, got -5",
        ),
        (
            vec!["run", "--data", b, "--spatial-scale", "-3"],
            "--spatial-scale must be a number > 0, got -3",
        ),
        (
            vec!["run", "--data", b, "--start-hours", "-1"],
            "--start-hours must be a number of hours >= 0",
        ),
        (
            vec!["fit-kernel", b, "--max-lag-km", "-1"],
            "--max-lag-km must be a number > 0, got -1",
        ),
        (
            vec!["fit-kernel", b, "--placement", "-340", "4.6"],
            "--placement SPATIAL must be a number > 0, got -340",
        ),
        (
            vec!["demo", "--speedup", "-2"],
            "--speedup must be a positive number, got -2",
        ),
    ] {
        assert_says(&refused(&args), &[says]);
    }
}

#[test]
fn a_placement_that_does_not_fit_names_the_largest_scales_that_would() {
    let blizzard = blizzard_1996_path();
    let b = blizzard.to_str().unwrap();
    let stderr = refused(&["run", "--data", b, "--spatial-scale", "5000"]);
    assert_says(
        &stderr,
        &[
            b,
            "spatial scale 5000 does not fit",
            "the largest spatial scale that fits is",
        ],
    );
    let stderr = refused(&["run", "--data", b, "--time-scale", "500"]);
    assert_says(
        &stderr,
        &[
            "time scale 500 from 0 h does not fit",
            "the largest time scale that fits from 0 h is",
        ],
    );
    let stderr = refused(&["run", "--data", b, "--start-hours", "10000"]);
    assert_says(&stderr, &["start 10000 h lies outside"]);
}
