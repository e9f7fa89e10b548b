//! Every bus sample as a ROS 2 message of package `quadstate_msgs`, from its layout table:
//! the `.msg` definition ([`definition`]) and the CDR payload ([`encode`] / [`decode`]) both
//! walk [`TypeSchema::fields`], so a field added to a sample is in its recording without a
//! second list to keep.
//!
//! Rules: a field keeps its Rust name and its element type (`u8` → `uint8`, `u32` → `uint32`,
//! `u64` → `uint64`, `f64` → `float64`, a contained sample → `quadstate_msgs/<Type>`); an
//! array is a fixed array, a two-dimensional one flattened row by row (`pose_covariance`,
//! 6×6, is `float64[36]`); padding fields (`_pad`) are left out and read back as zero.
//! Decoding is exact: `decode(encode(x)) == x` bit for bit.

use quadstate_messages::schema::{Elem, Field, HasSchema, TypeSchema};

use crate::cdr::{CdrError, CdrReader, CdrWriter};

/// The ROS 2 package of the quadstate message definitions.
pub const PACKAGE: &str = "quadstate_msgs";

/// The separator ROS 2 puts between a definition and each of its dependencies.
pub(crate) const DEPENDENCY_SEPARATOR: &str =
    "================================================================================";

fn is_padding(f: &Field) -> bool {
    f.name.starts_with('_')
}

fn count(f: &Field) -> usize {
    match f.rank {
        0 => 1,
        1 => f.dims[0],
        _ => f.dims[0] * f.dims[1],
    }
}

fn elem_type(e: Elem) -> String {
    match e {
        Elem::U8 => "uint8".into(),
        Elem::U32 => "uint32".into(),
        Elem::U64 => "uint64".into(),
        Elem::F64 => "float64".into(),
        Elem::Struct(t) => format!("{PACKAGE}/{}", t.name),
    }
}

/// The full ROS 2 name of a sample type's message (`quadstate_msgs/msg/ImuSample`).
pub fn message_name(t: &TypeSchema) -> String {
    format!("{PACKAGE}/msg/{}", t.name)
}

fn own_definition(t: &TypeSchema) -> String {
    let mut text = format!("# {}\n", t.summary);
    for f in t.fields.iter().filter(|f| !is_padding(f)) {
        let ty = elem_type(f.elem);
        match f.rank {
            0 => text += &format!("{ty} {}\n", f.name),
            _ => text += &format!("{ty}[{}] {}\n", count(f), f.name),
        }
    }
    text
}

fn dependencies(t: &'static TypeSchema, out: &mut Vec<&'static TypeSchema>) {
    for f in t.fields {
        if let Elem::Struct(inner) = f.elem {
            if !out.contains(&inner) {
                out.push(inner);
                dependencies(inner, out);
            }
        }
    }
}

/// The `ros2msg` schema text of a sample type: its own definition, then each type it
/// contains after the separator line and `MSG: quadstate_msgs/<Type>`.
pub fn definition(t: &'static TypeSchema) -> String {
    let mut text = own_definition(t);
    let mut deps = Vec::new();
    dependencies(t, &mut deps);
    for d in deps {
        text += &format!(
            "{DEPENDENCY_SEPARATOR}\nMSG: {PACKAGE}/{}\n{}",
            d.name,
            own_definition(d)
        );
    }
    text
}

fn word<const N: usize>(bytes: &[u8], at: usize) -> [u8; N] {
    let mut w = [0u8; N];
    if let Some(s) = bytes.get(at..at + N) {
        w.copy_from_slice(s);
    }
    w
}

fn encode_fields(t: &TypeSchema, bytes: &[u8], w: &mut CdrWriter) {
    for f in t.fields.iter().filter(|f| !is_padding(f)) {
        let n = count(f);
        let step = f.size / n.max(1);
        for i in 0..n {
            let at = f.offset + i * step;
            match f.elem {
                Elem::U8 => w.u8(bytes.get(at).copied().unwrap_or(0)),
                Elem::U32 => w.u32(u32::from_ne_bytes(word(bytes, at))),
                Elem::U64 => w.u64(u64::from_ne_bytes(word(bytes, at))),
                Elem::F64 => w.f64(f64::from_ne_bytes(word(bytes, at))),
                Elem::Struct(inner) => {
                    encode_fields(inner, bytes.get(at..at + step).unwrap_or(&[]), w)
                }
            }
        }
    }
}

fn decode_fields(t: &TypeSchema, bytes: &mut [u8], r: &mut CdrReader<'_>) -> Result<(), CdrError> {
    for f in t.fields.iter().filter(|f| !is_padding(f)) {
        let n = count(f);
        let step = f.size / n.max(1);
        for i in 0..n {
            let at = f.offset + i * step;
            let Some(dst) = bytes.get_mut(at..at + step) else {
                continue;
            };
            match f.elem {
                Elem::U8 => dst.copy_from_slice(&[r.u8()?]),
                Elem::U32 => dst.copy_from_slice(&r.u32()?.to_ne_bytes()),
                Elem::U64 => dst.copy_from_slice(&r.u64()?.to_ne_bytes()),
                Elem::F64 => dst.copy_from_slice(&r.f64()?.to_ne_bytes()),
                Elem::Struct(inner) => decode_fields(inner, dst, r)?,
            }
        }
    }
    Ok(())
}

/// A sample as its `quadstate_msgs` CDR message, into `buf` (reused).
pub fn encode_into<T: HasSchema>(value: &T, buf: Vec<u8>) -> Vec<u8> {
    let mut w = CdrWriter::with_buffer(buf);
    encode_fields(T::SCHEMA, bytemuck::bytes_of(value), &mut w);
    w.finish()
}

/// A sample as its `quadstate_msgs` CDR message.
pub fn encode<T: HasSchema>(value: &T) -> Vec<u8> {
    encode_into(value, Vec::new())
}

/// The sample a `quadstate_msgs` CDR message carries.
pub fn decode<T: HasSchema>(data: &[u8]) -> Result<T, CdrError> {
    let mut value = <T as bytemuck::Zeroable>::zeroed();
    let mut r = CdrReader::new(data)?;
    decode_fields(T::SCHEMA, bytemuck::bytes_of_mut(&mut value), &mut r)?;
    r.end()?;
    Ok(value)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use quadstate_messages::*;

    #[test]
    fn the_imu_definition_names_every_field_with_its_ros_type() {
        let d = definition(&schema::IMU_SAMPLE);
        let lines: Vec<&str> = d.lines().filter(|l| !l.starts_with('#')).collect();
        assert_eq!(
            lines,
            [
                "quadstate_msgs/Header header",
                "float64[3] gyro_radps",
                "float64[3] accel_mps2",
                "float64 temperature_c",
                "uint32 flags",
                DEPENDENCY_SEPARATOR,
                "MSG: quadstate_msgs/Header",
                "uint64 seq",
                "uint64 stamp_ns",
                "uint64 sent_ns",
            ]
        );
    }

    #[test]
    fn a_two_dimensional_array_is_flattened_and_a_contained_type_listed_once() {
        let d = definition(&schema::MOCAP_SAMPLE);
        assert!(d.contains("float64[36] pose_covariance\n"), "{d}");
        let d = definition(&schema::AIDING_STATUS);
        assert_eq!(d.matches("MSG: quadstate_msgs/AidRecord").count(), 1, "{d}");
        assert!(d.contains(&format!(
            "quadstate_msgs/AidRecord[{}] sources",
            aid_source::COUNT
        )));
    }

    #[test]
    fn every_sample_type_reads_back_bit_for_bit() {
        let mut e = StateEstimate::default();
        e.header.seq = 42;
        e.world_from_body = [f64::NAN, -0.0, f64::INFINITY, 1e-310];
        e.cov_diag[14] = 3.25;
        e.compute_ns = u32::MAX;
        let back: StateEstimate = decode(&encode(&e)).expect("decodes");
        assert_eq!(bytemuck::bytes_of(&back), bytemuck::bytes_of(&e));
        let mut h = Health::of(Role::Record);
        h.set_counters(RoleCounters::Record(RecordCounters {
            files: 3,
            ..Default::default()
        }));
        h.rejected_by_reason[2] = 9;
        let back: Health = decode(&encode(&h)).expect("decodes");
        assert_eq!(back, h);
        assert_eq!(back.record().files, 3);
        let mut a = AidingStatus::default();
        a.sources[1].nis = 2.5;
        a.sources[1].last_outcome = 2;
        let back: AidingStatus = decode(&encode(&a)).expect("decodes");
        // Bytes, not `==`: an unused source's NIS is NaN.
        assert_eq!(bytemuck::bytes_of(&back), bytemuck::bytes_of(&a));
    }

    #[test]
    fn a_message_of_another_type_is_refused() {
        let imu = encode(&ImuSample::default());
        assert!(decode::<StateEstimate>(&imu).is_err());
        assert!(matches!(
            decode::<Header>(&imu),
            Err(CdrError::TrailingBytes(_))
        ));
    }

    proptest! {
        #[test]
        fn any_mocap_sample_round_trips(
            seq in any::<u64>(), pos in any::<[f64; 3]>(), cov in any::<[f64; 6]>(),
            markers in any::<u32>(), flags in any::<u32>(),
        ) {
            let mut m = MocapSample { markers_used: markers, flags, pos_world_m: pos, ..Default::default() };
            m.header.seq = seq;
            m.pose_covariance[5] = cov;
            let back: MocapSample = decode(&encode(&m)).expect("decodes");
            prop_assert_eq!(bytemuck::bytes_of(&back), bytemuck::bytes_of(&m));
        }
    }
}
