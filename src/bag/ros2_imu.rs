//! The `/imu` channel's message: ROS 2 `sensor_msgs/msg/Imu`, CDR-encoded
//! (the field's convention, so Foxglove and PlotJuggler plot a bag's IMU with
//! no spherevo code), and its `ros2msg` schema text.
//!
//! # Encoding
//! Little-endian plain CDR (XCDR1) as ROS 2's rmw writes it: the 4-byte
//! encapsulation header `00 01 00 00` (CDR_LE), then the fields in order, each
//! primitive aligned to its own size counted from the end of the header:
//! ```text
//! header.stamp.sec i32, header.stamp.nanosec u32, header.frame_id string
//!   (u32 length including the NUL, the bytes, NUL)
//! orientation x y z w f64, orientation_covariance f64[9]
//! angular_velocity x y z f64, angular_velocity_covariance f64[9]
//! linear_acceleration x y z f64, linear_acceleration_covariance f64[9]
//! ```
//! Fixed-size arrays have no length prefix.
//!
//! Hand-written (about 100 lines) because no CDR or ROS 2 crate is among the
//! dependencies, and this one message of fixed layout needs none of a
//! general serializer's machinery. The decoder bounds-checks every read and
//! returns what is wrong as text (the caller names the bag, topic and
//! message).
//!
//! # Content
//! `header.stamp` is the sample's `timestamp_ns` (the message's log time),
//! `frame_id` is `"imu"`, the orientation is absent (`orientation_covariance[0]
//! = -1`, the message's convention), angular velocity and linear acceleration
//! are the sample's (IMU frame, `crate::stream::imu`), and their covariances
//! are diagonal from the noise when known (else all zero, "unknown").

use nalgebra::Vector3;

use crate::stream::ImuSample;

/// Topic of the IMU samples.
pub const IMU_TOPIC: &str = "/imu";
/// Schema name of the IMU channel.
pub const IMU_SCHEMA: &str = "sensor_msgs/msg/Imu";
/// Schema encoding of the IMU channel.
pub const ROS2MSG: &str = "ros2msg";
/// Message encoding of the IMU channel.
pub const CDR: &str = "cdr";
/// `frame_id` of every IMU message.
pub const IMU_FRAME: &str = "imu";

/// `sensor_msgs/msg/Imu` with its dependencies, `====`-separated, as ROS 2
/// writes a `ros2msg` schema.
pub const IMU_SCHEMA_TEXT: &str = "\
std_msgs/Header header
geometry_msgs/Quaternion orientation
float64[9] orientation_covariance
geometry_msgs/Vector3 angular_velocity
float64[9] angular_velocity_covariance
geometry_msgs/Vector3 linear_acceleration
float64[9] linear_acceleration_covariance
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
================================================================================
MSG: geometry_msgs/Quaternion
float64 x
float64 y
float64 z
float64 w
================================================================================
MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z
";

/// CDR little-endian encapsulation header.
const CDR_LE: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// Diagonal covariances of one IMU message (per axis, per sample).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ImuCovariance {
    /// Gyro variance per axis, (rad/s)^2; 0 = unknown.
    pub gyro_var: f64,
    /// Accelerometer variance per axis, (m/s^2)^2; 0 = unknown.
    pub accel_var: f64,
}

/// Size of one encoded message with `frame_id` "imu": 4 (encapsulation) + 8
/// (stamp) + 4 + 4 (string, which ends 8-aligned) + 32 + 72 + 24 + 72 + 24 + 72.
pub const IMU_MESSAGE_LEN: usize = 316;

fn align(out: &mut Vec<u8>, n: usize) {
    while !(out.len() - CDR_LE.len()).is_multiple_of(n) {
        out.push(0);
    }
}

fn put_f64(out: &mut Vec<u8>, v: f64) {
    align(out, 8);
    out.extend_from_slice(&v.to_le_bytes());
}

fn put_diagonal(out: &mut Vec<u8>, var: f64) {
    for i in 0..9 {
        put_f64(out, if i % 4 == 0 { var } else { 0.0 });
    }
}

/// Encodes `sample` into `out` (cleared first; reused without allocation once
/// it has the capacity of one message).
pub fn encode_imu(sample: &ImuSample, cov: &ImuCovariance, out: &mut Vec<u8>) {
    out.clear();
    out.extend_from_slice(&CDR_LE);
    let sec = (sample.timestamp_ns / 1_000_000_000) as i32;
    let nanosec = (sample.timestamp_ns % 1_000_000_000) as u32;
    out.extend_from_slice(&sec.to_le_bytes());
    out.extend_from_slice(&nanosec.to_le_bytes());
    out.extend_from_slice(&(IMU_FRAME.len() as u32 + 1).to_le_bytes());
    out.extend_from_slice(IMU_FRAME.as_bytes());
    out.push(0);
    for _ in 0..4 {
        put_f64(out, 0.0); // orientation x y z w (absent; w = 0 too)
    }
    put_f64(out, -1.0);
    for _ in 1..9 {
        put_f64(out, 0.0);
    }
    for v in sample.gyro_rad_s.iter() {
        put_f64(out, *v);
    }
    put_diagonal(out, cov.gyro_var);
    for v in sample.accel_m_s2.iter() {
        put_f64(out, *v);
    }
    put_diagonal(out, cov.accel_var);
}

/// Bounds-checked CDR reader over one message.
struct Cdr<'a> {
    b: &'a [u8],
    pos: usize,
}

impl<'a> Cdr<'a> {
    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8], String> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.b.len())
            .ok_or_else(|| format!("cut short at byte {} reading {what}", self.pos))?;
        let s = &self.b[self.pos..end];
        self.pos = end;
        Ok(s)
    }
    fn align(&mut self, n: usize) {
        while !(self.pos - CDR_LE.len()).is_multiple_of(n) {
            self.pos += 1;
        }
    }
    fn u32(&mut self, what: &str) -> Result<u32, String> {
        self.align(4);
        let s = self.take(4, what)?;
        Ok(u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
    }
    fn f64(&mut self, what: &str) -> Result<f64, String> {
        self.align(8);
        let s = self.take(8, what)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(s);
        Ok(f64::from_le_bytes(a))
    }
    fn vector3(&mut self, what: &str) -> Result<Vector3<f64>, String> {
        Ok(Vector3::new(
            self.f64(what)?,
            self.f64(what)?,
            self.f64(what)?,
        ))
    }
    fn skip_f64s(&mut self, n: usize, what: &str) -> Result<(), String> {
        for _ in 0..n {
            self.f64(what)?;
        }
        Ok(())
    }
}

/// Decodes one `/imu` message logged at `log_time` (ns): checks the
/// encapsulation, that `header.stamp` equals the log time, the `frame_id`,
/// that nothing follows the last field, and that the values are finite.
pub fn decode_imu(data: &[u8], log_time: u64) -> Result<ImuSample, String> {
    if data.len() < CDR_LE.len() || data[..2] != CDR_LE[..2] {
        return Err(format!(
            "not little-endian CDR: encapsulation header {:02x?}, expected {:02x?}",
            &data[..data.len().min(4)],
            &CDR_LE
        ));
    }
    let mut r = Cdr { b: data, pos: 4 };
    let sec = r.u32("header.stamp.sec")? as i32;
    let nanosec = r.u32("header.stamp.nanosec")?;
    if sec < 0 || nanosec >= 1_000_000_000 {
        return Err(format!("invalid header.stamp ({sec} s, {nanosec} ns)"));
    }
    let stamp = sec as u64 * 1_000_000_000 + u64::from(nanosec);
    if stamp != log_time {
        return Err(format!(
            "its header.stamp {stamp} ns differs from its log time"
        ));
    }
    let len = r.u32("header.frame_id length")? as usize;
    let frame = r.take(len, "header.frame_id")?;
    let frame = frame.strip_suffix(&[0]).unwrap_or(frame);
    if frame != IMU_FRAME.as_bytes() {
        return Err(format!(
            "frame_id `{}`, expected `{IMU_FRAME}`",
            String::from_utf8_lossy(frame)
        ));
    }
    r.skip_f64s(4 + 9, "orientation")?;
    let gyro = r.vector3("angular_velocity")?;
    r.skip_f64s(9, "angular_velocity_covariance")?;
    let accel = r.vector3("linear_acceleration")?;
    r.skip_f64s(9, "linear_acceleration_covariance")?;
    if r.pos != data.len() {
        return Err(format!(
            "{} bytes after the last field (a {}-byte message)",
            data.len() - r.pos,
            data.len()
        ));
    }
    let sample = ImuSample {
        timestamp_ns: stamp,
        gyro_rad_s: gyro,
        accel_m_s2: accel,
    };
    if !sample.is_finite() {
        return Err(format!(
            "non-finite values (angular_velocity {:?}, linear_acceleration {:?})",
            gyro.as_slice(),
            accel.as_slice()
        ));
    }
    Ok(sample)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> ImuSample {
        ImuSample {
            timestamp_ns: 12_345_678_901,
            gyro_rad_s: Vector3::new(0.1, -0.2, 3.5),
            accel_m_s2: Vector3::new(0.5, 9.8, -1.25),
        }
    }

    #[test]
    fn round_trips_and_has_the_documented_layout() {
        let mut out = Vec::new();
        let cov = ImuCovariance {
            gyro_var: 4e-6,
            accel_var: 2e-4,
        };
        encode_imu(&sample(), &cov, &mut out);
        assert_eq!(out.len(), IMU_MESSAGE_LEN);
        assert_eq!(&out[..4], &CDR_LE);
        // stamp: 12 s, 345678901 ns.
        assert_eq!(&out[4..8], &12i32.to_le_bytes());
        assert_eq!(&out[8..12], &345_678_901u32.to_le_bytes());
        assert_eq!(&out[12..16], &4u32.to_le_bytes());
        assert_eq!(&out[16..20], b"imu\0");
        // orientation_covariance[0] = -1 at 4 + 16 + 32.
        let at = 4 + 16 + 32;
        assert_eq!(&out[at..at + 8], &(-1.0f64).to_le_bytes());
        // angular_velocity.z after the orientation and its covariance.
        let at = 4 + 16 + 32 + 72 + 16;
        assert_eq!(&out[at..at + 8], &3.5f64.to_le_bytes());
        assert_eq!(decode_imu(&out, 12_345_678_901).unwrap(), sample());
    }

    #[test]
    fn rejects_what_is_wrong_and_never_panics() {
        let mut good = Vec::new();
        encode_imu(&sample(), &ImuCovariance::default(), &mut good);
        let e = decode_imu(&good, 1).unwrap_err();
        assert!(e.contains("log time"), "{e}");
        let mut big_endian = good.clone();
        big_endian[1] = 0x00;
        assert!(decode_imu(&big_endian, 12_345_678_901)
            .unwrap_err()
            .contains("CDR"));
        let mut long = good.clone();
        long.push(0);
        assert!(decode_imu(&long, 12_345_678_901)
            .unwrap_err()
            .contains("after the last field"));
        let mut frame = good.clone();
        frame[16] = b'x';
        assert!(decode_imu(&frame, 12_345_678_901)
            .unwrap_err()
            .contains("frame_id"));
        let mut huge = good.clone();
        huge[12..16].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(decode_imu(&huge, 12_345_678_901).is_err());
        for n in 0..good.len() {
            assert!(
                decode_imu(&good[..n], 12_345_678_901).is_err(),
                "prefix {n}"
            );
        }
        let mut nan = good.clone();
        let at = 4 + 16 + 32 + 72;
        nan[at..at + 8].copy_from_slice(&f64::NAN.to_le_bytes());
        assert!(decode_imu(&nan, 12_345_678_901)
            .unwrap_err()
            .contains("non-finite"));
    }
}
