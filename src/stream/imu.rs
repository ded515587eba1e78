//! Inertial samples into the pipeline: [`ImuSample`], one reading of the
//! autopilot's (or the simulator's) gyroscope and accelerometer.
//!
//! # Frames and clock
//! - The vectors are in the IMU's own frame `imu` (the autopilot's body
//!   frame, FRD on PX4 and ArduPilot). The rig file's `[imu]` block gives
//!   `R_rig_imu`, which maps IMU-frame vectors into the rig frame.
//! - `gyro_rad_s` is the angular velocity of the IMU frame relative to an
//!   inertial frame, expressed in the IMU frame: `omega_imu`.
//! - `accel_m_s2` is the specific force `f_imu = R_world_imu^T (a_world -
//!   g_world)`: at rest it points up and has the length of gravity.
//! - `timestamp_ns` is on the frame sets' clock (`CLOCK_MONOTONIC` on the
//!   vehicle, after TIMESYNC has mapped the autopilot's boot time to it;
//!   simulated time in `sim`). An unmodelled camera-IMU offset `d` (rig
//!   file `[imu] time_offset_ms`) means the sample was taken at camera time
//!   `timestamp_ns + d`.

use nalgebra::Vector3;

/// One gyroscope + accelerometer reading (module doc for the frames).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuSample {
    /// Sample time on the frame sets' clock, nanoseconds.
    pub timestamp_ns: u64,
    /// `omega_imu`, rad/s.
    pub gyro_rad_s: Vector3<f64>,
    /// Specific force `f_imu`, m/s^2 (includes gravity: +9.81 up at rest).
    pub accel_m_s2: Vector3<f64>,
}

impl ImuSample {
    /// Whether every value is finite (a sample that is not is dropped by
    /// every consumer, never integrated).
    pub fn is_finite(&self) -> bool {
        self.gyro_rad_s.iter().all(|v| v.is_finite())
            && self.accel_m_s2.iter().all(|v| v.is_finite())
    }
}
