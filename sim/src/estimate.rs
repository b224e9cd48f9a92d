//! The offline estimate (`clarity-sim estimate`): a mission spec and a CSV of readings run through
//! the server's own estimator, and the filtering posterior on the mission grid as JSON, so that the
//! filter can be scored against any other GP code (sim/docs/runner.md, "Offline estimate").
//!
//! The readings CSV has the header `t,x,y,value` for one field component and
//! `t,x,y,value0,value1,…` for more (as many as `model.components`): mission time in seconds from
//! the mission start (t0 = 0), position in metres in the spec's frame. Rows with the same time form
//! one batch, assimilated in one update as the server does a step; rows must come in non-decreasing
//! time. Blank lines are skipped. Every refusal names the line (1-based, the header is line 1) and,
//! where there is one, the column ([`CsvError`]).

use std::fmt;

use clarity_server::ModelError;
use clarity_server::api::{FieldError, GridInfo, MissionSpec};
use clarity_server::model::estimator::{Assimilation, EstimatorConfig, Measurement};
use clarity_server::model::filter::Filter;
use clarity_server::model::grid::Domain;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::runner::HEADLESS_MEMORY_BUDGET;

/// The filtering posterior at the time of the last reading, on the mission's regular grid.
///
/// Every per-node array is in the API's grid order: node k = j·nx + i (x fastest) sits at the cell
/// centre (x0_m + (i + ½)·dx_m, y0_m + (j + ½)·dy_m) ([`GridInfo::node`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Posterior {
    /// Mission time of the posterior (s): the last reading's.
    pub time_s: f64,
    /// How off-grid readings were assimilated (`exact`, `conservative` or `white`).
    pub method: Assimilation,
    pub grid: GridInfo,
    /// Posterior mean: one array of nx·ny values per field component.
    pub mean: Vec<Vec<f64>>,
    /// Posterior variance at each node, shared by all components.
    pub variance: Vec<f64>,
    /// Clarity 1/(1 + variance) at each node.
    pub clarity: Vec<f64>,
}

/// One row of the readings CSV.
#[derive(Debug, Clone, PartialEq)]
pub struct ReadingRow {
    /// The row's line in the file (1-based; the header is line 1).
    pub line: usize,
    /// Mission time (s).
    pub time: f64,
    /// Position (m).
    pub position: [f64; 2],
    /// One value per field component.
    pub values: Vec<f64>,
}

/// A column of the readings CSV: its 1-based number and its header name.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Column {
    pub number: usize,
    pub name: String,
}

impl fmt::Display for Column {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "column {} ({})", self.number, self.name)
    }
}

/// A refused readings CSV: where (line, and column where there is one) and why.
#[derive(Debug, Clone, PartialEq, Error)]
pub struct CsvError {
    /// 1-based; the header is line 1.
    pub line: usize,
    pub column: Option<Column>,
    pub kind: CsvErrorKind,
}

impl fmt::Display for CsvError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.column {
            Some(c) => write!(f, "line {}, {c}: {}", self.line, self.kind),
            None => write!(f, "line {}: {}", self.line, self.kind),
        }
    }
}

/// Why a readings CSV was refused.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum CsvErrorKind {
    #[error("the file is empty; expected the header `{expected}`")]
    Empty { expected: String },
    #[error("the header must be `{expected}` for model.components = {components}, got `{got}`")]
    Header {
        expected: String,
        got: String,
        components: usize,
    },
    #[error("no readings after the header")]
    NoReadings,
    #[error("expected {expected} comma-separated fields (`{header}`), got {got}")]
    FieldCount {
        expected: usize,
        got: usize,
        header: String,
    },
    #[error("`{text}` is not a number")]
    NotANumber { text: String },
    #[error("the field is empty, expected a number")]
    EmptyField,
    #[error("`{text}` is not a finite number")]
    NotFinite { text: String },
    #[error(
        "time {time} s is before {previous} s on line {previous_line}; rows must be in \
         non-decreasing time"
    )]
    TimeBackwards {
        time: f64,
        previous: f64,
        previous_line: usize,
    },
    #[error("time {time} s is before the mission start, 0 s")]
    BeforeStart { time: f64 },
    /// The estimator refused the reading (a position outside the domain, say).
    #[error("{0}")]
    Refused(Box<ModelError>),
}

/// Why an offline estimate failed.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum EstimateError {
    /// The mission spec is invalid (as the API would refuse it).
    #[error("invalid mission spec: {0}")]
    Spec(#[from] FieldError),
    /// The readings CSV is invalid.
    #[error(transparent)]
    Csv(#[from] CsvError),
    /// The estimator could not be built for the spec.
    #[error("the filter: {0}")]
    Filter(ModelError),
    #[error("the mission grid is not a regular grid")]
    IrregularGrid,
}

/// The header the readings CSV must have for `components` field components.
pub fn header(components: usize) -> Vec<String> {
    let mut names: Vec<String> = ["t", "x", "y"].map(String::from).into();
    if components == 1 {
        names.push("value".into());
    } else {
        names.extend((0..components).map(|c| format!("value{c}")));
    }
    names
}

/// Column k (from 0) of the header `names`, as an error names it.
fn column(names: &[String], k: usize) -> Option<Column> {
    Some(Column {
        number: k + 1,
        name: names[k].clone(),
    })
}

/// The header line (line `line`) names exactly `names`, else the first column that differs.
fn check_header(
    line: usize,
    head: &str,
    names: &[String],
    components: usize,
) -> Result<(), CsvError> {
    let expected = names.join(",");
    let got: Vec<&str> = head.split(',').map(str::trim).collect();
    if got != names {
        // The first column that differs: a wrong name, a missing column or an extra one.
        let number = names
            .iter()
            .zip(&got)
            .position(|(n, g)| n != g)
            .unwrap_or(names.len().min(got.len()));
        let name = got
            .get(number)
            .copied()
            .or(names.get(number).map(String::as_str))
            .unwrap_or_default()
            .to_string();
        return Err(CsvError {
            line,
            column: Some(Column {
                number: number + 1,
                name,
            }),
            kind: CsvErrorKind::Header {
                expected,
                got: head.trim().to_string(),
                components,
            },
        });
    }
    Ok(())
}

/// One data line's fields as finite numbers, one per column of `names`.
fn parse_fields(line: usize, text: &str, names: &[String]) -> Result<Vec<f64>, CsvError> {
    let fields: Vec<&str> = text.split(',').map(str::trim).collect();
    if fields.len() != names.len() {
        return Err(CsvError {
            line,
            column: None,
            kind: CsvErrorKind::FieldCount {
                expected: names.len(),
                got: fields.len(),
                header: names.join(","),
            },
        });
    }
    let mut numbers = Vec::with_capacity(fields.len());
    for (k, field) in fields.iter().enumerate() {
        let kind = match field.parse::<f64>() {
            Ok(v) if v.is_finite() => {
                numbers.push(v);
                continue;
            }
            Ok(_) => CsvErrorKind::NotFinite {
                text: field.to_string(),
            },
            Err(_) if field.is_empty() => CsvErrorKind::EmptyField,
            Err(_) => CsvErrorKind::NotANumber {
                text: field.to_string(),
            },
        };
        return Err(CsvError {
            line,
            column: column(names, k),
            kind,
        });
    }
    Ok(numbers)
}

/// Parses a readings CSV for `components` field components: the header, then one reading per
/// line, in non-decreasing time. Fields are trimmed; blank lines are skipped.
pub fn parse_readings(text: &str, components: usize) -> Result<Vec<ReadingRow>, CsvError> {
    let names = header(components);
    let expected = names.join(",");
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l))
        .filter(|(_, l)| !l.trim().is_empty());
    let Some((line, head)) = lines.next() else {
        return Err(CsvError {
            line: 1,
            column: None,
            kind: CsvErrorKind::Empty { expected },
        });
    };
    check_header(line, head, &names, components)?;
    let mut rows: Vec<ReadingRow> = Vec::new();
    for (line, text) in lines {
        let numbers = parse_fields(line, text, &names)?;
        let time = numbers[0];
        if let Some(prev) = rows.last()
            && time < prev.time
        {
            return Err(CsvError {
                line,
                column: column(&names, 0),
                kind: CsvErrorKind::TimeBackwards {
                    time,
                    previous: prev.time,
                    previous_line: prev.line,
                },
            });
        }
        rows.push(ReadingRow {
            line,
            time,
            position: [numbers[1], numbers[2]],
            values: numbers[3..].to_vec(),
        });
    }
    if rows.is_empty() {
        return Err(CsvError {
            line: line + 1,
            column: None,
            kind: CsvErrorKind::NoReadings,
        });
    }
    Ok(rows)
}

/// Runs the estimator of `spec` (validated) over the readings CSV `csv` and returns the posterior
/// at the last reading's time: one filter, started at t0 = 0 with `method`, its grid and exact
/// state within [`HEADLESS_MEMORY_BUDGET`] as a headless run's (no copies for late readings).
pub fn estimate(
    spec: &MissionSpec,
    csv: &str,
    method: Assimilation,
) -> Result<Posterior, EstimateError> {
    spec.validate()?;
    let grid = spec.grid(HEADLESS_MEMORY_BUDGET, 1)?;
    let rows = parse_readings(csv, spec.model.components)?;
    let config = EstimatorConfig {
        memory_budget: HEADLESS_MEMORY_BUDGET,
        ..EstimatorConfig::for_model(&spec.model, method)
    };
    // The spec's tiles, as its mission ran; the exact GP is one filter over every position.
    let tiles = match method {
        Assimilation::Exact => None,
        _ => spec
            .tiles
            .map(|t| t.layout())
            .transpose()
            .map_err(EstimateError::Filter)?,
    };
    let mut est =
        Filter::new(grid, spec.model, config, 0.0, tiles).map_err(EstimateError::Filter)?;
    assimilate_rows(&mut est, &rows)?;
    posterior_of(&est, method)
}

/// Assimilates `rows` (in non-decreasing time) batch by batch: each group of equal times in one
/// update. A refused reading names its line, and the column of the coordinate that is off.
pub fn assimilate_rows(est: &mut Filter, rows: &[ReadingRow]) -> Result<(), CsvError> {
    let names = header(est.model().components);
    if let Some(first) = rows.first()
        && first.time < est.time()
    {
        return Err(CsvError {
            line: first.line,
            column: column(&names, 0),
            kind: if est.time() == 0.0 {
                CsvErrorKind::BeforeStart { time: first.time }
            } else {
                CsvErrorKind::Refused(Box::new(ModelError::InThePast {
                    time: first.time,
                    filter_time: est.time(),
                }))
            },
        });
    }
    let domain = *est.grid().domain();
    let mut batch: Vec<Measurement> = Vec::new();
    for group in rows.chunk_by(|a, b| a.time == b.time) {
        batch.clear();
        for row in group {
            // The estimator's own check, so the message is its own; done per row to name the line.
            domain
                .check("measurement.position", row.position)
                .map_err(|e| CsvError {
                    line: row.line,
                    column: column(&names, off_axis(&domain, row.position)),
                    kind: CsvErrorKind::Refused(Box::new(e)),
                })?;
            batch.push(Measurement {
                position: row.position,
                values: row.values.clone(),
            });
        }
        est.assimilate(group[0].time, &batch)
            .map_err(|e| CsvError {
                line: group[0].line,
                column: None,
                kind: CsvErrorKind::Refused(Box::new(e)),
            })?;
    }
    Ok(())
}

/// 1 (x) if x lies outside the domain's x range, else 2 (y): the column index of the offending
/// coordinate of a position outside `domain`.
fn off_axis(domain: &Domain, p: [f64; 2]) -> usize {
    let ([x0, _], [w, _]) = (domain.origin(), domain.size());
    if (x0..=x0 + w).contains(&p[0]) { 2 } else { 1 }
}

/// The posterior of `est` now, as written by `clarity-sim estimate`.
pub fn posterior_of(est: &Filter, method: Assimilation) -> Result<Posterior, EstimateError> {
    let grid = est.grid();
    let grid_info = GridInfo::of(grid).ok_or(EstimateError::IrregularGrid)?;
    let mean = (0..est.model().components)
        .map(|c| est.mean_map(c))
        .collect::<Result<Vec<_>, _>>()
        .map_err(EstimateError::Filter)?;
    Ok(Posterior {
        time_s: est.time(),
        method,
        grid: grid_info,
        mean,
        variance: est.variance_map().map_err(EstimateError::Filter)?,
        clarity: est.clarity_map().map_err(EstimateError::Filter)?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err(text: &str, components: usize) -> CsvError {
        parse_readings(text, components).unwrap_err()
    }

    #[test]
    fn rows_parse_with_their_lines_and_blank_lines_are_skipped() {
        let rows = parse_readings("\u{feff}t, x, y, value\r\n0,1,2,3\n\n5,6,7,-8.5\n", 1).unwrap();
        assert_eq!(rows.len(), 2);
        assert_eq!(
            rows[1],
            ReadingRow {
                line: 4,
                time: 5.0,
                position: [6.0, 7.0],
                values: vec![-8.5],
            }
        );
        let rows = parse_readings("t,x,y,value0,value1\n1,2,3,4,5\n", 2).unwrap();
        assert_eq!(rows[0].values, vec![4.0, 5.0]);
    }

    #[test]
    fn refusals_name_the_line_and_column() {
        assert!(matches!(err("", 1).kind, CsvErrorKind::Empty { .. }));
        assert_eq!(err("t,x,y,value\n", 1).kind, CsvErrorKind::NoReadings);
        let e = err("t,x,y,value\n", 2);
        assert_eq!((e.line, e.column.unwrap().number), (1, 4));
        let e = err("t,x,y,value0,value1,value2\n", 2);
        assert_eq!(e.column.unwrap().name, "value2");
        let e = err("t,x,y\n", 1);
        assert_eq!(e.column.unwrap().name, "value");
        let e = err("t,x,y,value\n0,1,2\n", 1);
        assert_eq!(e.line, 2);
        assert!(matches!(e.kind, CsvErrorKind::FieldCount { got: 3, .. }));
        let e = err("t,x,y,value\n0,1,2,3\n1,abc,2,3\n", 1);
        assert_eq!(e.to_string(), "line 3, column 2 (x): `abc` is not a number");
        let e = err("t,x,y,value\n0,1,2,NaN\n", 1);
        assert_eq!(e.column.unwrap().number, 4);
        assert!(matches!(e.kind, CsvErrorKind::NotFinite { .. }));
        let e = err("t,x,y,value\n0,1,,3\n", 1);
        assert_eq!(e.kind, CsvErrorKind::EmptyField);
        let e = err("t,x,y,value\n5,1,2,3\n4,1,2,3\n", 1);
        assert_eq!(
            e.to_string(),
            "line 3, column 1 (t): time 4 s is before 5 s on line 2; rows must be in \
             non-decreasing time"
        );
    }

    /// An estimate holds one filter, not the server's three copies: the large scenario (4 GB of
    /// tiles, 13.2 GB with the copies) gets past the grid's budget to its readings.
    #[test]
    fn an_estimate_counts_one_copy_of_the_filter() {
        use clarity_server::api::ClockSpec;
        let spec = crate::scenario::Scenario::preset("large")
            .unwrap()
            .mission_spec(1, 50.0, ClockSpec::Lockstep { deadline_s: 30.0 });
        let grid = spec.grid(u64::MAX, 1).unwrap();
        let copies = clarity_server::mission::lag::FILTER_COPIES;
        assert!(spec.memory_bytes(&grid, copies) > u128::from(HEADLESS_MEMORY_BUDGET));
        assert!(spec.memory_bytes(&grid, 1) <= u128::from(HEADLESS_MEMORY_BUDGET));
        let header = "t,x,y,value0,value1\n";
        match estimate(&spec, header, Assimilation::Conservative) {
            Err(EstimateError::Csv(e)) => assert_eq!(e.kind, CsvErrorKind::NoReadings),
            other => panic!("expected the readings to be refused, got {:?}", other.err()),
        }
    }
}
