//! Tests of [`super`] (calibrate::uncertainty).

use super::*;
use crate::solve::pso::StopRule;
use crate::solve::PhaseSolution;

/// Phases along a smooth breath whose rotations carry errors of 0.2° per axis while
/// their regions claim 0.1°: the self-check reads a ratio near 2, the extra
/// covariance is near the 0.03 deg² per axis unclaimed, and with it carried the check
/// reads 1. Claims that are right read 1 and add nothing beyond noise. Regions wide
/// along two axes and thin along the third, where the errors exceed them twice, read
/// near 2 too (a trace would have called them three times too wide).
#[test]
fn the_phases_scatter_shows_what_their_regions_leave_out() {
    let run_axes = |true_deg: f64, claimed_deg: [f64; 3]| {
        let mut rng = crate::rng::SplitMix64::new(9);
        let s = true_deg.to_radians();
        let c = claimed_deg.map(f64::to_radians);
        let cov = [
            c[0] * c[0],
            0.0,
            0.0,
            0.0,
            c[1] * c[1],
            0.0,
            0.0,
            0.0,
            c[2] * c[2],
        ];
        let mut phases = Vec::new();
        let mut regions = Vec::new();
        for cycle in 0..2u32 {
            for phase in 0..90u32 {
                let breath = 0.05 * (std::f64::consts::TAU * phase as f64 / 90.0).sin();
                let err = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * s;
                let truth = nalgebra::Rotation3::from_scaled_axis(Vector3::new(0.1, breath, 0.02));
                let r = nalgebra::Rotation3::from_scaled_axis(err) * truth;
                phases.push(PhaseResult {
                    cycle,
                    phase,
                    frames: [None, None],
                    solution: Some(PhaseSolution {
                        params: r.scaled_axis().as_slice().to_vec(),
                        fitness_swarm: 0.0,
                        fitness: 0.0,
                        iterations: 0,
                        stop: StopRule::Stagnation,
                        refine_iterations: 0,
                        restarts: 0,
                    }),
                });
                regions.push(region(Matrix3::from_row_slice(&cov)));
            }
        }
        phase_scatter(&phases, &regions, RotationMode::Unit, 90).unwrap()
    };
    let run = |true_deg: f64, claimed_deg: f64| run_axes(true_deg, [claimed_deg; 3]);
    let low = run(0.2, 0.1);
    assert_eq!(low.triples, 176);
    assert!((low.ratio - 2.0).abs() < 0.25, "{low:?}");
    assert!((low.ratio_after - 1.0).abs() < 0.05, "{low:?}");
    // 0.2² − 0.1² = 0.03 deg² per axis: √(3·0.03) = 0.30° RMS.
    assert!((low.extra_sigma_deg - 0.30).abs() < 0.05, "{low:?}");
    assert!(scatter_warning(&low).is_some_and(|w| w.contains("more")));
    let right = run(0.1, 0.1);
    assert!((right.ratio - 1.0).abs() < 0.12, "{right:?}");
    assert!(right.extra_sigma_deg < 0.06, "{right:?}");
    assert!(scatter_warning(&right).is_none());
    let thin = run_axes(0.1, [0.3, 0.3, 0.05]);
    assert!((thin.ratio - 2.0).abs() < 0.3, "{thin:?}");
    assert!(scatter_warning(&thin).is_some_and(|w| w.contains("more")));
    // Wider than the errors in every direction: the other warning.
    let wide = run_axes(0.05, [0.3, 0.3, 0.15]);
    assert!(wide.ratio < 0.5, "{wide:?}");
    assert!(scatter_warning(&wide).is_some_and(|w| w.contains("less")));
}

/// The moments from group sums equal the definition with every `V_k` as a dense matrix
/// (`tr(V_j M V_k M)` by matrix products), on random phases: two frames of each
/// sequence or one, markers per frame 3–8, Jacobians of 1–4 columns, a projector that
/// is not exactly symmetric (as rounding leaves it).
#[test]
fn the_moments_from_group_sums_are_the_dense_traces() {
    let mut rng = crate::rng::SplitMix64::new(17);
    let mut uniform = || (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0;
    for case in 0..40 {
        let frames: Vec<(usize, u8)> = match case % 3 {
            0 => vec![(0, 1), (1, 2)],
            1 => vec![(4, 2)],
            _ => vec![(2, 1), (3, 1), (5, 2)],
        };
        let mut orig: Vec<Origin> = Vec::new();
        for &(f, seq) in &frames {
            let markers = 3 + case % 6;
            for _ in 0..markers {
                for axis in 0..3 {
                    orig.push((f, axis, seq));
                }
            }
        }
        let m = orig.len();
        let d = 1 + case % 4;
        let r = DVector::from_fn(m, |_, _| uniform());
        let j = DMatrix::from_fn(m, d, |_, _| uniform());
        let inv = (j.transpose() * &j).try_inverse().expect("full rank");
        let mut proj = DMatrix::<f64>::identity(m, m) - &j * inv * j.transpose();
        proj[(0, 1)] += 1e-3;
        let (mut a, mut b) = (DMatrix::zeros(7, 7), DVector::zeros(7));
        moments(&orig, &r, &proj, &mut a, &mut b);
        let v = structures(&orig);
        for x in 0..7 {
            let want_b = (r.transpose() * &v[x] * &r)[(0, 0)];
            assert!(
                (b[x] - want_b).abs() <= 1e-12 * want_b.abs().max(1.0),
                "case {case} b{x}"
            );
            for y in 0..7 {
                let want = (&v[x] * &proj * &v[y] * &proj).trace();
                assert!(
                    (a[(x, y)] - want).abs() <= 1e-12 * want.abs().max(1.0),
                    "case {case} a{x}{y}: {} vs {want}",
                    a[(x, y)]
                );
            }
        }
    }
}
