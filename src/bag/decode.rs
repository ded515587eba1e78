//! Decoding of one message into an image, a ground-truth pose or an IMU sample, with the
//! checks that name what is wrong with it (errors as text, wrapped by the
//! caller with the bag, topic and message index).

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use prost::Message as _;

use super::proto::{self, PoseInFrame, RawImage};
use super::reader::{CameraSpec, Role};
use super::{MONO8, WORLD_FRAME};
use crate::stream::ImuSample;
use crate::track::image::GrayImage;

/// Tolerance on the norm of a ground-truth quaternion.
const QUATERNION_NORM_TOL: f64 = 1e-3;

/// A decoded message, or why it could not be.
pub(super) enum Decoded {
    Image(GrayImage),
    Pose(Isometry3<f64>),
    Imu(ImuSample),
}

/// Checks a message's own timestamp against its log time.
fn check_stamp(stamp: Option<&proto::Timestamp>, log_time: u64) -> Result<(), String> {
    match stamp.and_then(proto::timestamp_to_ns) {
        Some(t) if t == log_time => Ok(()),
        Some(t) => Err(format!("its timestamp {t} ns differs from its log time")),
        None => Err(format!("missing or invalid timestamp ({stamp:?})")),
    }
}

pub(super) fn decode(
    cameras: &[CameraSpec],
    role: Role,
    log_time: u64,
    data: &[u8],
) -> Result<Decoded, String> {
    match role {
        Role::Camera(i) => decode_image(&cameras[i], log_time, data).map(Decoded::Image),
        Role::GroundTruth => decode_pose(log_time, data).map(Decoded::Pose),
        Role::Imu => super::ros2_imu::decode_imu(data, log_time).map(Decoded::Imu),
    }
}

fn decode_image(cam: &CameraSpec, log_time: u64, data: &[u8]) -> Result<GrayImage, String> {
    let msg = RawImage::decode(data).map_err(|e| format!("not a foxglove.RawImage: {e}"))?;
    if msg.encoding != MONO8 {
        return Err(format!("encoding `{}`, expected `{MONO8}`", msg.encoding));
    }
    check_stamp(msg.timestamp.as_ref(), log_time)?;
    if msg.frame_id != cam.name {
        return Err(format!(
            "frame_id `{}`, expected the camera's name `{}`",
            msg.frame_id, cam.name
        ));
    }
    let (w, h, step) = (msg.width as usize, msg.height as usize, msg.step as usize);
    if (w, h) != (cam.width, cam.height) {
        return Err(format!(
            "image is {w}x{h}, rig.toml says {}x{}",
            cam.width, cam.height
        ));
    }
    if step < w {
        return Err(format!("step {step} is smaller than the width {w}"));
    }
    let expected = step.checked_mul(h);
    if expected != Some(msg.data.len()) {
        return Err(format!(
            "data has {} bytes, expected step * height = {step} * {h}",
            msg.data.len()
        ));
    }
    GrayImage::from_vec(w, h, step, msg.data).map_err(|e| format!("{e}"))
}

fn decode_pose(log_time: u64, data: &[u8]) -> Result<Isometry3<f64>, String> {
    let msg = PoseInFrame::decode(data).map_err(|e| format!("not a foxglove.PoseInFrame: {e}"))?;
    check_stamp(msg.timestamp.as_ref(), log_time)?;
    if msg.frame_id != WORLD_FRAME {
        return Err(format!(
            "frame_id `{}`, expected `{WORLD_FRAME}`",
            msg.frame_id
        ));
    }
    let pose = msg.pose.ok_or("no pose")?;
    let p = pose.position.unwrap_or_default();
    let q = pose.orientation.ok_or("no orientation")?;
    let position = Vector3::new(p.x, p.y, p.z);
    let quaternion = Quaternion::new(q.w, q.x, q.y, q.z);
    let finite = position
        .iter()
        .chain(quaternion.coords.iter())
        .all(|v| v.is_finite());
    if !finite || (quaternion.norm() - 1.0).abs() > QUATERNION_NORM_TOL {
        return Err(format!(
            "not a rigid motion (position {:?}, quaternion xyzw {:?})",
            position.as_slice(),
            quaternion.coords.as_slice()
        ));
    }
    Ok(Isometry3::from_parts(
        Translation3::from(position),
        UnitQuaternion::from_quaternion(quaternion),
    ))
}
