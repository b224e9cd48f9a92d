//! The mission step semantics shared by the HTTP service and the headless runner.

use clarity_server::mission::step::{Reading, assimilate_batch};
use clarity_server::model::estimator::{Estimator, EstimatorConfig, FieldModel, Measurement};
use clarity_server::model::filter::Filter;
use clarity_server::model::grid::{Domain, Grid};
use clarity_server::model::kernel::{Matern, SpatialKernel, SpatialShape, TemporalKernel};

fn estimator() -> Filter {
    let model = FieldModel::new(
        TemporalKernel::new(Matern::Half, 2.0, 600.0).unwrap(),
        SpatialKernel::new(SpatialShape::Matern12, 300.0).unwrap(),
        0.5,
        2,
    )
    .unwrap();
    let grid = Grid::regular(Domain::from_size(1_000.0, 800.0).unwrap(), 100.0, 100.0).unwrap();
    Estimator::new(grid, model, EstimatorConfig::default(), 0.0)
        .unwrap()
        .into()
}

fn readings() -> Vec<Reading> {
    let mut out = Vec::new();
    for agent in 0..3u32 {
        for (seq, time) in [5.0, 10.0, 10.0].into_iter().enumerate() {
            let x = 100.0 + 250.0 * agent as f64 + 40.0 * seq as f64;
            out.push(Reading {
                agent,
                sequence: seq as u64,
                time,
                position: [x, 300.0 + 70.0 * seq as f64],
                values: vec![agent as f64 - 1.0, 0.3 * seq as f64],
            });
        }
    }
    out
}

#[test]
fn arrival_order_does_not_change_a_bit_and_each_time_is_one_update() {
    let mut a = estimator();
    let mut in_order = readings();
    assimilate_batch(&mut a, &mut in_order).unwrap();

    let mut b = estimator();
    let mut shuffled = readings();
    shuffled.reverse();
    shuffled.swap(1, 5);
    assimilate_batch(&mut b, &mut shuffled).unwrap();
    assert_eq!(a.clarity_map().unwrap(), b.clarity_map().unwrap());
    assert_eq!(a.mean_map(0).unwrap(), b.mean_map(0).unwrap());

    // The reference: per distinct time, one update with the readings in (agent, sequence) order.
    let mut c = estimator();
    let take = |t: f64| -> Vec<Measurement> {
        readings()
            .into_iter()
            .filter(|r| r.time == t)
            .map(|r| Measurement {
                position: r.position,
                values: r.values,
            })
            .collect()
    };
    c.assimilate(5.0, &take(5.0)).unwrap();
    c.assimilate(10.0, &take(10.0)).unwrap();
    assert_eq!(a.clarity_map().unwrap(), c.clarity_map().unwrap());
    assert_eq!(a.mean_map(1).unwrap(), c.mean_map(1).unwrap());
    assert_eq!(a.time(), 10.0);
}

#[test]
fn a_non_finite_time_is_refused_before_anything_changes() {
    let mut a = estimator();
    let before = a.clarity_map().unwrap();
    let mut batch = readings();
    batch[4].time = f64::NAN;
    assert!(assimilate_batch(&mut a, &mut batch).is_err());
    assert_eq!(a.clarity_map().unwrap(), before);
    assert_eq!(a.time(), 0.0);
}
