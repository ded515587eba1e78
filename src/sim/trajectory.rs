//! Trajectories the renderer flies: the common [`Trajectory`] trait ("the
//! rig's pose at time t"), recorded flights read from TUM files
//! ([`Recorded`]), and the check that a flight keeps the rig clear of the
//! hallway's walls ([`check_clearance`]).
//!
//! # Recorded flights
//! A TUM file holds `t x y z qx qy qz qw` per line (seconds, metres, the
//! body in a z-up world; extra columns are ignored, `#` lines and blank
//! lines skipped), at any rate. [`Recorded::from_tum`] maps every sample to
//! the hallway's frame (y down) and the rig:
//! ```text
//! p_hall      = R_hall_zup (K p_zup) + c
//! R_hall_rig  = R_hall_zup R_zup_body R_body_rig
//! ```
//! with `R_hall_zup: (x, y, z) -> (x, -z, y)` (a proper rotation: up, +z,
//! becomes -y), `K` the position scale (`--trajectory-scale`), `R_body_rig`
//! the mount (`--mount`) and `c` the shift that puts the centre of the
//! scaled path's bounding box at the hallway's centre. Time is counted from
//! the first sample. [`Recorded::pose_at`] resamples at any time: linear
//! interpolation of the positions and slerp of the rotations between the
//! two samples around `t` (held at the ends), so frame sets at `n / fps`
//! need not fall on samples.
//!
//! # Clearance
//! The renderer's images stay sharp and every camera inside the box only
//! when the camera centres keep [`WALL_CLEARANCE_M`] from every wall (the
//! built-in flights keep 1.5 m and more). [`check_clearance`] checks the
//! rig centre and every camera centre at the frame times and names the
//! first time and position that break it.

use std::fmt;
use std::path::{Path, PathBuf};

use nalgebra::Vector3;
use nalgebra::{Isometry3, Matrix3, Point3, Quaternion, Rotation3, Translation3, UnitQuaternion};

use crate::geometry::rig::Rig;

/// Least distance of the rig centre and of every camera centre to any wall
/// of the hallway, metres.
pub const WALL_CLEARANCE_M: f64 = 1.0;

/// A flight: the rig's pose `T_world_rig` (hallway frame) at any time.
pub trait Trajectory: Send + Sync {
    /// `T_world_rig` at `t_s` seconds from the start.
    fn pose_at(&self, t_s: f64) -> Isometry3<f64>;
    /// Length of the flight in seconds; `None` for a flight without end
    /// (the built-in loop).
    fn duration_s(&self) -> Option<f64>;
}

impl<T: Trajectory + ?Sized> Trajectory for Box<T> {
    fn pose_at(&self, t_s: f64) -> Isometry3<f64> {
        (**self).pose_at(t_s)
    }
    fn duration_s(&self) -> Option<f64> {
        (**self).duration_s()
    }
}

impl Trajectory for crate::sim::flight::Flight {
    fn pose_at(&self, t_s: f64) -> Isometry3<f64> {
        crate::sim::flight::Flight::pose_at(self, t_s)
    }
    fn duration_s(&self) -> Option<f64> {
        None
    }
}

/// Errors of reading or placing a recorded trajectory.
#[derive(Debug, Clone, PartialEq)]
pub enum TrajectoryError {
    /// The file cannot be read.
    Io { path: PathBuf, message: String },
    /// A line that is not `t x y z qx qy qz qw` (1-based line number).
    Line {
        path: PathBuf,
        line: usize,
        message: String,
    },
    /// A timestamp not after the previous one.
    NonIncreasing {
        path: PathBuf,
        line: usize,
        t_s: f64,
        previous_s: f64,
    },
    /// Fewer than two poses.
    TooFew { path: PathBuf, poses: usize },
    /// A bad `--mount` or `--trajectory-scale`.
    Option { message: String },
    /// The rig comes closer to a wall than [`WALL_CLEARANCE_M`].
    Clearance {
        /// Time in the flight's own clock (the file's timestamps for a
        /// recorded flight), seconds.
        t_s: f64,
        /// What came close: `rig centre` or `camera k`.
        what: String,
        /// Its position in the hallway frame, metres.
        position_hallway_m: Vector3<f64>,
        /// The recorded position (as in the file) when there is one.
        position_recorded_m: Option<Vector3<f64>>,
        distance_m: f64,
    },
}

impl fmt::Display for TrajectoryError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Io { path, message } => write!(f, "{}: cannot read: {message}", path.display()),
            Self::Line {
                path,
                line,
                message,
            } => write!(f, "{} line {line}: {message}", path.display()),
            Self::NonIncreasing {
                path,
                line,
                t_s,
                previous_s,
            } => write!(
                f,
                "{} line {line}: timestamp {t_s} s is not after the previous one ({previous_s} s)",
                path.display()
            ),
            Self::TooFew { path, poses } => write!(
                f,
                "{}: {poses} pose(s); a trajectory needs at least 2",
                path.display()
            ),
            Self::Option { message } => f.write_str(message),
            Self::Clearance {
                t_s,
                what,
                position_hallway_m: p,
                position_recorded_m,
                distance_m,
            } => {
                write!(
                    f,
                    "the trajectory leaves the hallway's clearance at t = {t_s:.3} s: the {what} \
                     at ({:.3}, {:.3}, {:.3}) m in the hallway is {distance_m:.3} m from a wall \
                     (at least {WALL_CLEARANCE_M} m needed)",
                    p.x, p.y, p.z
                )?;
                if let Some(r) = position_recorded_m {
                    write!(
                        f,
                        "; recorded position ({:.3}, {:.3}, {:.3}) m: scale it down \
                         (--trajectory-scale) or shorten it (--frames)",
                        r.x, r.y, r.z
                    )?;
                }
                Ok(())
            }
        }
    }
}

impl std::error::Error for TrajectoryError {}

/// One pose of a TUM file.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TumPose {
    pub t_s: f64,
    pub position: Vector3<f64>,
    pub rotation: UnitQuaternion<f64>,
}

/// Parses TUM text (`path` only names it in errors).
pub fn parse_tum(path: &Path, text: &str) -> Result<Vec<TumPose>, TrajectoryError> {
    let mut out: Vec<TumPose> = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let line = i + 1;
        let l = raw.trim();
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        let bad = |message: String| TrajectoryError::Line {
            path: path.to_path_buf(),
            line,
            message,
        };
        let mut v = [0.0f64; 8];
        let mut fields = l.split_whitespace();
        for (k, slot) in v.iter_mut().enumerate() {
            let Some(s) = fields.next() else {
                return Err(bad(format!(
                    "{k} column(s); expected `t x y z qx qy qz qw`"
                )));
            };
            *slot = match s.parse::<f64>() {
                Ok(x) if x.is_finite() => x,
                _ => {
                    return Err(bad(format!(
                        "column {}: `{s}` is not a finite number",
                        k + 1
                    )))
                }
            };
        }
        let q = Quaternion::new(v[7], v[4], v[5], v[6]);
        let n = q.norm();
        if !(n > 1e-6) {
            return Err(bad(format!("quaternion of norm {n}: not a rotation")));
        }
        if let Some(prev) = out.last() {
            if !(v[0] > prev.t_s) {
                return Err(TrajectoryError::NonIncreasing {
                    path: path.to_path_buf(),
                    line,
                    t_s: v[0],
                    previous_s: prev.t_s,
                });
            }
        }
        out.push(TumPose {
            t_s: v[0],
            position: Vector3::new(v[1], v[2], v[3]),
            rotation: UnitQuaternion::from_quaternion(q),
        });
    }
    if out.len() < 2 {
        return Err(TrajectoryError::TooFew {
            path: path.to_path_buf(),
            poses: out.len(),
        });
    }
    Ok(out)
}

/// Parses `--mount qw,qx,qy,qz` (normalised).
pub fn parse_mount(s: &str) -> Result<UnitQuaternion<f64>, TrajectoryError> {
    let bad = || TrajectoryError::Option {
        message: format!("--mount {s}: expected `qw,qx,qy,qz`, four numbers of a rotation"),
    };
    let v: Vec<f64> = s
        .split(',')
        .map(|x| x.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| bad())?;
    if v.len() != 4 || !v.iter().all(|x| x.is_finite()) {
        return Err(bad());
    }
    let q = Quaternion::new(v[0], v[1], v[2], v[3]);
    if !(q.norm() > 1e-6) {
        return Err(bad());
    }
    Ok(UnitQuaternion::from_quaternion(q))
}

/// `R_hall_zup`: `(x, y, z)_zup -> (x, -z, y)` in the hallway (y down).
pub fn r_hall_zup() -> Rotation3<f64> {
    Rotation3::from_matrix_unchecked(Matrix3::new(
        1.0, 0.0, 0.0, //
        0.0, 0.0, -1.0, //
        0.0, 1.0, 0.0,
    ))
}

/// How a recorded flight is placed in the hallway.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Placement {
    /// `R_body_rig`: the rig in the recorded body's frame.
    pub r_body_rig: UnitQuaternion<f64>,
    /// Factor on the recorded positions (not on time or rotations).
    pub scale: f64,
}

impl Default for Placement {
    fn default() -> Self {
        Self {
            r_body_rig: UnitQuaternion::identity(),
            scale: 1.0,
        }
    }
}

/// A recorded flight placed in the hallway (module doc).
#[derive(Debug, Clone, PartialEq)]
pub struct Recorded {
    /// Sample times from the first sample, seconds.
    times_s: Vec<f64>,
    /// `T_world_rig` (hallway frame) at the samples.
    poses: Vec<Isometry3<f64>>,
    /// Timestamp of the first sample in the file, seconds.
    t0_s: f64,
    /// The shift `c` of the module doc.
    centre_shift: Vector3<f64>,
    scale: f64,
}

impl Recorded {
    /// Reads and places a TUM file.
    pub fn from_tum(path: &Path, placement: &Placement) -> Result<Self, TrajectoryError> {
        let text = std::fs::read_to_string(path).map_err(|e| TrajectoryError::Io {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        let samples = parse_tum(path, &text)?;
        Self::from_samples(&samples, placement)
    }

    /// Places parsed samples (at least two, increasing times).
    pub fn from_samples(
        samples: &[TumPose],
        placement: &Placement,
    ) -> Result<Self, TrajectoryError> {
        if samples.len() < 2 {
            return Err(TrajectoryError::TooFew {
                path: PathBuf::from("<samples>"),
                poses: samples.len(),
            });
        }
        let k = placement.scale;
        if !(k.is_finite() && k > 0.0) {
            return Err(TrajectoryError::Option {
                message: format!("--trajectory-scale {k}: expected a positive factor"),
            });
        }
        let r_hz = UnitQuaternion::from_rotation_matrix(&r_hall_zup());
        let mapped: Vec<Vector3<f64>> = samples.iter().map(|s| r_hz * (s.position * k)).collect();
        let mut lo = Vector3::repeat(f64::MAX);
        let mut hi = Vector3::repeat(f64::MIN);
        for p in &mapped {
            lo = lo.inf(p);
            hi = hi.sup(p);
        }
        let centre_shift = -(lo + hi) * 0.5;
        let t0_s = samples[0].t_s;
        let times_s = samples.iter().map(|s| s.t_s - t0_s).collect();
        let poses = samples
            .iter()
            .zip(&mapped)
            .map(|(s, p)| {
                Isometry3::from_parts(
                    Translation3::from(p + centre_shift),
                    r_hz * s.rotation * placement.r_body_rig,
                )
            })
            .collect();
        Ok(Self {
            times_s,
            poses,
            t0_s,
            centre_shift,
            scale: k,
        })
    }

    /// Timestamp of the first sample in the file, seconds.
    pub fn start_s(&self) -> f64 {
        self.t0_s
    }

    /// Samples in the file.
    pub fn samples(&self) -> usize {
        self.poses.len()
    }

    /// The recorded (file) position of a hallway position.
    pub fn recorded_position(&self, p_hall: &Vector3<f64>) -> Vector3<f64> {
        r_hall_zup().inverse() * (p_hall - self.centre_shift) / self.scale
    }
}

impl Trajectory for Recorded {
    fn pose_at(&self, t_s: f64) -> Isometry3<f64> {
        let t = if t_s.is_finite() { t_s } else { 0.0 };
        let last = self.times_s.len() - 1;
        if t <= 0.0 {
            return self.poses[0];
        }
        if t >= self.times_s[last] {
            return self.poses[last];
        }
        let i = self
            .times_s
            .partition_point(|&x| x <= t)
            .saturating_sub(1)
            .min(last - 1);
        let (t0, t1) = (self.times_s[i], self.times_s[i + 1]);
        let a = ((t - t0) / (t1 - t0)).clamp(0.0, 1.0);
        let (p0, p1) = (&self.poses[i], &self.poses[i + 1]);
        let p = p0.translation.vector.lerp(&p1.translation.vector, a);
        let r = p0.rotation.slerp(&p1.rotation, a);
        Isometry3::from_parts(Translation3::from(p), r)
    }

    fn duration_s(&self) -> Option<f64> {
        self.times_s.last().copied()
    }
}

/// Frame sets of a flight of `duration_s` at `fps` (frame `n` at `n / fps`,
/// the last at or before the end).
pub fn frames_of(duration_s: f64, fps: f64) -> u64 {
    if !(duration_s >= 0.0 && fps > 0.0) {
        return 1;
    }
    // The small tolerance keeps a frame that falls on the end by rounding.
    (duration_s * fps + 1e-6).floor() as u64 + 1
}

/// Checks that the rig centre and every camera centre keep
/// [`WALL_CLEARANCE_M`] from the walls (half extents `half`) at the `frames`
/// frame times `n / fps`. `clock_offset_s` is added to the reported time
/// (the file's first timestamp for a recorded flight); `recorded` maps a
/// hallway position back to the file's for the message.
pub fn check_clearance(
    flight: &dyn Trajectory,
    rig: &Rig,
    half: &Vector3<f64>,
    frames: u64,
    fps: f64,
    clock_offset_s: f64,
    recorded: Option<&Recorded>,
) -> Result<(), TrajectoryError> {
    let dt = if fps > 0.0 { 1.0 / fps } else { 0.0 };
    for n in 0..frames {
        let t = n as f64 * dt;
        let pose = flight.pose_at(t);
        let points = std::iter::once(("rig centre".to_string(), Vector3::zeros())).chain(
            rig.cameras
                .iter()
                .enumerate()
                .map(|(k, c)| (format!("camera {k}"), c.t_rig_cam)),
        );
        for (what, offset) in points {
            let p = (pose * Point3::from(offset)).coords;
            let d = (0..3)
                .map(|k| half[k] - p[k].abs())
                .fold(f64::INFINITY, f64::min);
            if !(d >= WALL_CLEARANCE_M) {
                let rig_centre = pose.translation.vector;
                return Err(TrajectoryError::Clearance {
                    t_s: t + clock_offset_s,
                    what,
                    position_hallway_m: p,
                    position_recorded_m: recorded.map(|r| r.recorded_position(&rig_centre)),
                    distance_m: d,
                });
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p(name: &str) -> PathBuf {
        PathBuf::from(name)
    }

    #[test]
    fn parses_comments_extra_columns_and_normalises() {
        let text = "# t x y z qx qy qz qw\n\n0.0 1 2 3 0 0 0 2 extra 7\n  0.5 1 2 4 0 0 0 1\n";
        let s = parse_tum(&p("a.tum"), text).unwrap();
        assert_eq!(s.len(), 2);
        assert_eq!(s[1].t_s, 0.5);
        assert_eq!(s[1].position, Vector3::new(1.0, 2.0, 4.0));
        assert!((s[0].rotation.w - 1.0).abs() < 1e-15);
    }

    #[test]
    fn parse_errors_name_the_file_and_line() {
        let cases = [
            (
                "0 1 2 3 0 0 0 1\n0.1 1 2 3 0 0 0\n",
                "b.tum line 2",
                "7 column",
            ),
            (
                "# c\n0 1 2 3 0 0 0 1\n0.1 1 x 3 0 0 0 1\n",
                "b.tum line 3",
                "`x`",
            ),
            (
                "0 1 2 3 0 0 0 1\n0.1 1 2 3 0 0 0 0\n",
                "b.tum line 2",
                "quaternion",
            ),
            (
                "0 1 2 3 0 0 0 1\n0.2 1 2 3 0 0 0 1\n0.2 1 2 3 0 0 0 1\n",
                "b.tum line 3",
                "not after",
            ),
            (
                "0 1 2 nan 0 0 0 1\n0.2 1 2 3 0 0 0 1\n",
                "b.tum line 1",
                "finite",
            ),
            ("# only\n0 1 2 3 0 0 0 1\n", "b.tum: 1 pose", "at least 2"),
        ];
        for (text, place, what) in cases {
            let e = parse_tum(&p("b.tum"), text).unwrap_err().to_string();
            assert!(e.contains(place) && e.contains(what), "{e}");
        }
    }

    #[test]
    fn mount_parses_and_rejects() {
        let q = parse_mount("0.7071068, 0, 0, 0.7071068").unwrap();
        assert!((q.angle() - std::f64::consts::FRAC_PI_2).abs() < 1e-6);
        for bad in ["1,0,0", "a,b,c,d", "0,0,0,0", "1,0,0,0,0"] {
            assert!(parse_mount(bad)
                .unwrap_err()
                .to_string()
                .contains("--mount"));
        }
    }

    fn samples() -> Vec<TumPose> {
        vec![
            TumPose {
                t_s: 10.0,
                position: Vector3::new(0.0, 0.0, 0.0),
                rotation: UnitQuaternion::identity(),
            },
            TumPose {
                t_s: 11.0,
                position: Vector3::new(2.0, 0.0, 1.0),
                rotation: UnitQuaternion::from_scaled_axis(Vector3::z() * 1.0),
            },
            TumPose {
                t_s: 13.0,
                position: Vector3::new(2.0, 4.0, 1.0),
                rotation: UnitQuaternion::from_scaled_axis(Vector3::z() * 1.0),
            },
        ]
    }

    #[test]
    fn resampling_is_linear_in_position_and_slerp_in_rotation() {
        let r = Recorded::from_samples(&samples(), &Placement::default()).unwrap();
        assert_eq!(r.duration_s(), Some(3.0));
        assert_eq!(r.start_s(), 10.0);
        let r_hz = r_hall_zup();
        let c = r.pose_at(0.0).translation.vector;
        // Bounding box centred: x 0..2, y(zup) 0..4, z(zup) 0..1.
        assert!(
            (c - r_hz * Vector3::new(-1.0, -2.0, -0.5)).norm() < 1e-12,
            "{c}"
        );
        // A quarter of the way to the second sample.
        let q = r.pose_at(0.25);
        let expect = r_hz * Vector3::new(0.5 - 1.0, -2.0, 0.25 - 0.5);
        assert!((q.translation.vector - expect).norm() < 1e-12);
        let angle = q.rotation.angle_to(&r.pose_at(0.0).rotation);
        assert!((angle - 0.25).abs() < 1e-12, "{angle}");
        // Between the 2nd and 3rd samples (2 s apart): half way at t = 2.
        let m = r.pose_at(2.0);
        let expect = r_hz * Vector3::new(1.0, 0.0, 0.5);
        assert!((m.translation.vector - expect).norm() < 1e-12);
        // Held at the ends, samples exact.
        assert_eq!(r.pose_at(-1.0), r.pose_at(0.0));
        assert_eq!(r.pose_at(5.0), r.pose_at(3.0));
        assert_eq!(r.pose_at(f64::NAN), r.pose_at(0.0));
        assert_eq!(frames_of(3.0, 30.0), 91);
        assert_eq!(frames_of(2.99, 30.0), 90);
        // The file's position comes back.
        let back = r.recorded_position(&m.translation.vector);
        assert!((back - Vector3::new(2.0, 2.0, 1.0)).norm() < 1e-12);
    }

    #[test]
    fn z_up_becomes_minus_y_and_mount_and_scale_apply() {
        let mount = UnitQuaternion::from_scaled_axis(Vector3::y() * 0.3);
        let r = Recorded::from_samples(
            &samples(),
            &Placement {
                r_body_rig: mount,
                scale: 0.5,
            },
        )
        .unwrap();
        // Recorded +z of 1 m, scaled by 0.5: -0.5 m in hallway y.
        let d = r.pose_at(1.0).translation.vector - r.pose_at(0.0).translation.vector;
        assert!((d - Vector3::new(1.0, -0.5, 0.0)).norm() < 1e-12, "{d}");
        // Rotation: R_hall_zup R_zup_body R_body_rig.
        let expect = UnitQuaternion::from_rotation_matrix(&r_hall_zup())
            * UnitQuaternion::from_scaled_axis(Vector3::z() * 1.0)
            * mount;
        assert!(r.pose_at(1.0).rotation.angle_to(&expect) < 1e-12);
        assert!(
            (r_hall_zup().matrix().determinant() - 1.0).abs() < 1e-15,
            "proper rotation"
        );
        let bad = Placement {
            scale: 0.0,
            ..Placement::default()
        };
        assert!(Recorded::from_samples(&samples(), &bad).is_err());
    }

    #[test]
    fn clearance_names_time_and_position() {
        let rig = Rig::builtin_uav();
        let half = Vector3::new(5.0, 10.0, 10.0);
        let r = Recorded::from_samples(&samples(), &Placement::default()).unwrap();
        assert!(check_clearance(&r, &rig, &half, 91, 30.0, 10.0, Some(&r)).is_ok());
        // 2 m along x, centred: scaled by 4.5 the rig starts 0.5 m from the
        // -x wall.
        let big = Recorded::from_samples(
            &samples(),
            &Placement {
                scale: 4.5,
                ..Placement::default()
            },
        )
        .unwrap();
        let e = check_clearance(&big, &rig, &half, 91, 30.0, 10.0, Some(&big)).unwrap_err();
        let TrajectoryError::Clearance {
            t_s,
            position_hallway_m,
            position_recorded_m,
            distance_m,
            ..
        } = &e
        else {
            panic!("{e}");
        };
        assert!(*t_s == 10.0, "{e}");
        assert!(*distance_m < WALL_CLEARANCE_M);
        assert!((position_hallway_m.x + 4.5).abs() < 1e-9, "{e}");
        assert!(position_recorded_m.unwrap().norm() < 0.1, "{e}");
        let msg = e.to_string();
        assert!(
            msg.contains("t = 10.0") && msg.contains("m in the hallway"),
            "{msg}"
        );
    }
}
