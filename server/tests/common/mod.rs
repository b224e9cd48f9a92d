//! What several test binaries share. Each includes this module with `mod common;` and uses only
//! part of it, hence the `dead_code` allowances.

pub mod batch_gp;

/// Classical RK4 of y' = f(y) from y0 over [0, t] in `steps` steps: the oracle, independent of the
/// closed forms it checks.
#[allow(dead_code)]
pub fn rk4_steps(f: impl Fn(f64) -> f64, y0: f64, t: f64, steps: usize) -> f64 {
    let h = t / steps as f64;
    let mut y = y0;
    for _ in 0..steps {
        let k1 = f(y);
        let k2 = f(y + 0.5 * h * k1);
        let k3 = f(y + 0.5 * h * k2);
        let k4 = f(y + h * k3);
        y += h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4);
    }
    y
}

/// [`rk4_steps`] with steps of at most `h`.
#[allow(dead_code)]
pub fn rk4(f: impl Fn(f64) -> f64, y0: f64, t: f64, h: f64) -> f64 {
    rk4_steps(f, y0, t, ((t / h).ceil() as usize).max(1))
}
