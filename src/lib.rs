//! spherevo: visual odometry of a rig of non-overlapping cameras treated as
//! one spherical camera (Kim, Hwangbo, Kanade, "Motion estimation using
//! multiple non-overlapping cameras for small unmanned aerial vehicles").
pub mod geometry;
