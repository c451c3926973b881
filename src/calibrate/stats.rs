//! Small statistics the evaluation and the uncertainty share. Uses nothing of the crate.

/// Student's t quantile (two-sided 95 %) for `dof` degrees of freedom: Cornish–Fisher
/// expansion about the normal's 1.959964 (within 1e-2) from 5 on, exact below.
pub fn t975(dof: usize) -> f64 {
    // Below 5 the expansion falls short (by 0.007 at 4, 0.13 at 2, 3.0 at 1): the exact
    // quantiles.
    const SMALL: [f64; 4] = [12.706_205, 4.302_653, 3.182_446, 2.776_445];
    if dof < 5 {
        return SMALL[dof.max(1) - 1];
    }
    let z: f64 = 1.959_963_985;
    let n = dof.max(1) as f64;
    let z3 = z.powi(3);
    let z5 = z.powi(5);
    let z7 = z.powi(7);
    z + (z3 + z) / (4.0 * n)
        + (5.0 * z5 + 16.0 * z3 + 3.0 * z) / (96.0 * n * n)
        + (3.0 * z7 + 19.0 * z5 + 17.0 * z3 - 15.0 * z) / (384.0 * n * n * n)
}

/// Median of a list (mean of the middle two for even lengths).
pub fn median(values: &[f64]) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    let mut v = values.to_vec();
    v.sort_by(|a, b| a.total_cmp(b));
    let m = v.len() / 2;
    Some(if v.len() % 2 == 1 {
        v[m]
    } else {
        0.5 * (v[m - 1] + v[m])
    })
}
