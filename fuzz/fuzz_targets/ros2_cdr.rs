#![no_main]
//! Any bytes as each ROS 2 message type TEMU reads (CDR with its
//! encapsulation header): decoding never panics; what decodes re-encodes to
//! a payload that decodes to the same value (compared as its encoding, so
//! that NaN fields compare equal).
use libfuzzer_sys::fuzz_target;
use temu_ros2::cdr::{self, CompressedImage, Float64, Image, JointState, RosString, WrenchStamped};

fn round_trip<T>(data: &[u8], ty: &'static str)
where
    T: for<'de> serde::Deserialize<'de> + serde::Serialize,
{
    if let Ok(v) = cdr::decode::<T>(data, ty) {
        let bytes = cdr::encode(&v);
        let again: T = cdr::decode(&bytes, ty).expect("re-encoded decodes");
        assert_eq!(cdr::encode(&again), bytes);
    }
}

fuzz_target!(|data: &[u8]| {
    let _ = cdr::decode::<Image>(data, "sensor_msgs/Image");
    let _ = cdr::decode::<CompressedImage>(data, "sensor_msgs/CompressedImage");
    round_trip::<WrenchStamped>(data, "geometry_msgs/WrenchStamped");
    round_trip::<JointState>(data, "sensor_msgs/JointState");
    round_trip::<Float64>(data, "std_msgs/Float64");
    round_trip::<RosString>(data, "std_msgs/String");
});
