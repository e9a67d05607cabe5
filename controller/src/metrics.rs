//! Prediction metrics of the paper (eq. 13): RMSE of a predicted horizon and its running
//! average ARMSE over a run. Allocation-free.

/// `RMSE(Y, Y_hat) = sqrt(||Y_{t+1:t+N} - Y_hat_{t+1:t+N}||^2 / N)` over a horizon of `n`
/// steps; `y` and `y_hat` hold the horizon time-major (`n * joints` values).
///
/// # Panics
/// If the slices differ in length or `n` is zero.
#[must_use]
pub fn rmse(y: &[f32], y_hat: &[f32], n: usize) -> f64 {
    assert!(y.len() == y_hat.len() && n > 0, "rmse: extents");
    let s: f64 = y
        .iter()
        .zip(y_hat)
        .map(|(&a, &b)| (f64::from(a) - f64::from(b)).powi(2))
        .sum();
    (s / n as f64).sqrt()
}

/// `ARMSE = (1/t) sum_i RMSE_i`, accumulated one horizon at a time.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Armse {
    sum: f64,
    count: u64,
}

impl Armse {
    /// Adds one horizon's RMSE.
    pub fn push(&mut self, rmse: f64) {
        self.sum += rmse;
        self.count += 1;
    }

    /// The average so far (`None` before the first horizon).
    #[must_use]
    pub fn value(&self) -> Option<f64> {
        (self.count > 0).then(|| self.sum / self.count as f64)
    }

    /// Horizons accumulated.
    #[must_use]
    pub const fn count(&self) -> u64 {
        self.count
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rmse_and_armse() {
        // Two steps, three joints: errors 1 and 2 on one joint.
        let y = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let y_hat = [1.0, 0.0, 0.0, 2.0, 0.0, 0.0];
        let r = rmse(&y, &y_hat, 2);
        assert!((r - (5.0f64 / 2.0).sqrt()).abs() < 1e-12);
        let mut a = Armse::default();
        assert_eq!(a.value(), None);
        a.push(1.0);
        a.push(3.0);
        assert_eq!(a.value(), Some(2.0));
        assert_eq!(a.count(), 2);
    }
}
