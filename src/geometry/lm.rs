//! The Levenberg-Marquardt engine of every refinement in `geometry`: the
//! central (5 dof) and generalized (6 dof) relative-pose refinements, the
//! bundle adjustment's window solve (Schur complement) and its motion-only
//! pose refinement. The engine owns the damping and the accept / reject
//! decisions; each problem keeps its own cost, Jacobian, linear solve and
//! parameter update ([`LmProblem`]), and its buffers: the engine allocates
//! nothing.
//!
//! # Maths
//! At the current estimate `x` the problem has linearised its robust cost
//! `C(x) = sum rho(|r_i|^2)` (`robust_loss`) into the Gauss-Newton system
//! `H = sum rho' J^T J`, `g = sum rho' J^T r`. Each try:
//! 1. **Damped step.** The problem solves `(H + D(lambda)) delta = -g`,
//!    with the Marquardt damping `D(lambda) = lambda diag(H)` plus a tiny
//!    absolute floor that keeps unobserved directions regular (the floor is
//!    the problem's: it depends on the units of its parameters). A
//!    singular system or a non-finite step is reported as such.
//! 2. **Acceptance test.** The problem applies the step (`x' = x [+] delta`,
//!    on its manifold) and evaluates `C(x')`; the step is **accepted iff
//!    `C(x') < C(x)`** (and the problem's own validity checks pass, e.g.
//!    enough residuals). An accepted step becomes the new estimate and the
//!    problem relinearises there.
//! 3. **Damping update.** Accepted: `lambda <- max(lambda / 10,
//!    lambda_min)` (trust the quadratic model more); rejected or singular:
//!    `lambda <- 10 lambda` (closer to a short gradient step). The run stops
//!    when the problem reports convergence on an accepted step (relative
//!    cost decrease or step norm below its tolerances), when `lambda`
//!    exceeds `lambda_max` after a rejection (no descent left), or after
//!    `max_tries` tries (accepted plus rejected).
//!
//! The policies where the refinements historically differ are settings,
//! so that each keeps its exact results: whether a singular system may
//! also end the run at `lambda_max` ([`LmSettings::stop_on_singular`]) and
//! whether a non-finite step ends the run or counts as a rejection
//! ([`LmSettings::non_finite`]).

use nalgebra::{SMatrix, SVector};

/// Outcome of [`LmProblem::solve_damped`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StepSolve {
    /// The step is stored in the problem, ready for [`LmProblem::try_step`].
    Solved,
    /// The damped system is not positive definite.
    Singular,
    /// The step has non-finite entries.
    NonFinite,
}

/// Outcome of [`LmProblem::try_step`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StepTrial {
    /// The cost decreased; the problem kept the step. `converged`: the
    /// problem's tolerances say stop.
    Accepted { converged: bool },
    /// The cost did not decrease (or the step was invalid); the problem
    /// kept its estimate.
    Rejected,
}

/// A least-squares problem driven by [`minimize`].
pub trait LmProblem {
    /// Called at the start of every try (`index` from 0), before the
    /// solve; a problem may change its cost there (e.g. enable a gate).
    fn begin_try(&mut self, _index: u32) {}
    /// Solves `(H + D(lambda)) delta = -g` at the current estimate.
    fn solve_damped(&mut self, lambda: f64) -> StepSolve;
    /// Applies the last solved step, evaluates the cost and keeps the step
    /// iff the cost decreased (module doc, step 2).
    fn try_step(&mut self) -> StepTrial;
}

/// What a non-finite step does.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NonFiniteStep {
    /// End the run ([`LmStop::NonFiniteStep`]).
    Stop,
    /// Count it as a rejection: raise the damping and try again.
    Reject,
}

/// Settings of [`minimize`] (module doc).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LmSettings {
    /// Tries at most (accepted plus rejected plus singular).
    pub max_tries: u32,
    pub initial_lambda: f64,
    /// Floor of `lambda` after an accepted step.
    pub min_lambda: f64,
    /// The run ends when a rejection raises `lambda` above this.
    pub max_lambda: f64,
    /// A singular system also ends the run when it raises `lambda` above
    /// `max_lambda`.
    pub stop_on_singular: bool,
    pub non_finite: NonFiniteStep,
}

/// Why [`minimize`] stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LmStop {
    Converged,
    MaxTries,
    /// `lambda` exceeded `max_lambda`: no descent direction left.
    DampingLimit,
    NonFiniteStep,
}

/// Result of [`minimize`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LmReport {
    /// Tries made (accepted, rejected and singular).
    pub tries: u32,
    pub accepted: u32,
    pub stop: LmStop,
}

/// The damped step of a small dense problem: solves
/// `(H + lambda max(H_kk, rel_floor) + abs_floor) delta = -g` by Cholesky
/// (module doc, step 1; the floors are the problem's). The central and the
/// generalized refinements share it.
pub fn dense_damped_step<const N: usize>(
    h: &SMatrix<f64, N, N>,
    g: &SVector<f64, N>,
    lambda: f64,
    rel_floor: f64,
    abs_floor: f64,
) -> Result<SVector<f64, N>, StepSolve> {
    let mut a = *h;
    for k in 0..N {
        a[(k, k)] += lambda * h[(k, k)].max(rel_floor) + abs_floor;
    }
    let chol = a.cholesky().ok_or(StepSolve::Singular)?;
    let delta = -chol.solve(g);
    if delta.iter().all(|v| v.is_finite()) {
        Ok(delta)
    } else {
        Err(StepSolve::NonFinite)
    }
}

/// Runs Levenberg-Marquardt on `problem` (module doc).
pub fn minimize<P: LmProblem>(problem: &mut P, settings: &LmSettings) -> LmReport {
    let mut lambda = settings.initial_lambda;
    let mut tries = 0u32;
    let mut accepted = 0u32;
    let mut stop = LmStop::MaxTries;
    while tries < settings.max_tries {
        problem.begin_try(tries);
        tries += 1;
        match problem.solve_damped(lambda) {
            StepSolve::Solved => {}
            StepSolve::Singular => {
                lambda *= 10.0;
                if settings.stop_on_singular && lambda > settings.max_lambda {
                    stop = LmStop::DampingLimit;
                    break;
                }
                continue;
            }
            StepSolve::NonFinite => match settings.non_finite {
                NonFiniteStep::Stop => {
                    stop = LmStop::NonFiniteStep;
                    break;
                }
                NonFiniteStep::Reject => {
                    lambda *= 10.0;
                    continue;
                }
            },
        }
        match problem.try_step() {
            StepTrial::Accepted { converged } => {
                accepted += 1;
                lambda = (lambda * 0.1).max(settings.min_lambda);
                if converged {
                    stop = LmStop::Converged;
                    break;
                }
            }
            StepTrial::Rejected => {
                lambda *= 10.0;
                if lambda > settings.max_lambda {
                    stop = LmStop::DampingLimit;
                    break;
                }
            }
        }
    }
    LmReport {
        tries,
        accepted,
        stop,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `C(x) = sum (x - a_i)^2 / 2` in one dimension, with a scripted
    /// singular first solve: the engine must reach the mean, count the
    /// tries and follow the damping rules.
    struct Mean<'a> {
        a: &'a [f64],
        x: f64,
        delta: f64,
        singular_first: bool,
        lambdas: Vec<f64>,
    }

    impl Mean<'_> {
        fn cost(&self, x: f64) -> f64 {
            self.a.iter().map(|a| 0.5 * (x - a) * (x - a)).sum()
        }
    }

    impl LmProblem for Mean<'_> {
        fn solve_damped(&mut self, lambda: f64) -> StepSolve {
            self.lambdas.push(lambda);
            if std::mem::take(&mut self.singular_first) {
                return StepSolve::Singular;
            }
            let h = self.a.len() as f64;
            let g: f64 = self.a.iter().map(|a| self.x - a).sum();
            self.delta = -g / (h + lambda * h);
            StepSolve::Solved
        }

        fn try_step(&mut self) -> StepTrial {
            let cand = self.x + self.delta;
            if self.cost(cand) < self.cost(self.x) {
                let converged = self.delta.abs() < 1e-12;
                self.x = cand;
                StepTrial::Accepted { converged }
            } else {
                StepTrial::Rejected
            }
        }
    }

    fn settings() -> LmSettings {
        LmSettings {
            max_tries: 50,
            initial_lambda: 1e-4,
            min_lambda: 1e-12,
            max_lambda: 1e12,
            stop_on_singular: true,
            non_finite: NonFiniteStep::Stop,
        }
    }

    #[test]
    fn reaches_the_minimum_with_the_documented_damping() {
        let a = [1.0, 2.0, 6.0];
        let mut p = Mean {
            a: &a,
            x: -10.0,
            delta: 0.0,
            singular_first: true,
            lambdas: Vec::new(),
        };
        let report = minimize(&mut p, &settings());
        assert!((p.x - 3.0).abs() < 1e-9, "{}", p.x);
        // Singular: x10; accepted: /10.
        assert_eq!(p.lambdas[0], 1e-4);
        assert_eq!(p.lambdas[1], 1e-3);
        assert!((p.lambdas[2] - 1e-4).abs() < 1e-18);
        assert!(report.accepted >= 1 && report.tries <= 50);
        assert_ne!(report.stop, LmStop::NonFiniteStep);
        // At the minimum every step is rejected until the damping limit.
        let report = minimize(
            &mut p,
            &LmSettings {
                max_tries: 1000,
                ..settings()
            },
        );
        assert!(matches!(
            report.stop,
            LmStop::DampingLimit | LmStop::Converged
        ));
        // A zero try budget does nothing.
        let report = minimize(
            &mut p,
            &LmSettings {
                max_tries: 0,
                ..settings()
            },
        );
        assert_eq!((report.tries, report.accepted), (0, 0));
    }

    /// With `stop_on_singular`, a problem that is always singular ends at
    /// the damping limit; without it, it uses up its tries.
    #[test]
    fn singular_policy() {
        struct Never;
        impl LmProblem for Never {
            fn solve_damped(&mut self, _: f64) -> StepSolve {
                StepSolve::Singular
            }
            fn try_step(&mut self) -> StepTrial {
                unreachable!("never solved")
            }
        }
        let s = LmSettings {
            max_tries: 100,
            ..settings()
        };
        let r = minimize(&mut Never, &s);
        assert_eq!(r.stop, LmStop::DampingLimit);
        assert_eq!(r.tries, 17, "1e-4 * 10^17 > 1e12");
        let r = minimize(
            &mut Never,
            &LmSettings {
                stop_on_singular: false,
                ..s
            },
        );
        assert_eq!((r.stop, r.tries), (LmStop::MaxTries, 100));
    }
}
