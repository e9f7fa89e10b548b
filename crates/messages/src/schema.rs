//! The layout of every sample as data: what a binding in another language is generated from.
//!
//! Contract:
//! - every field's offset is `core::mem::offset_of!` and its size `size_of` of its own type,
//!   both taken by the compiler from the Rust type, never written by hand;
//! - the fields of each type tile it: they start at 0, each begins where the one before
//!   ends, and the last ends at the type's size (the samples carry their padding as named
//!   `_pad` fields), so a field added to a type but not listed here fails
//!   [`TypeSchema::check_tiling`] and its test;
//! - [`TYPES`] lists every type a topic carries, each after the types it contains.
//!
//! `quadstate schema --python` turns this into the Python package's ctypes structures; a test
//! there checks the Python side's offsets against these.

use core::mem::{align_of, offset_of, size_of};
use iceoryx2::prelude::ZeroCopySend;

use crate::*;

/// A field's element type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Elem {
    U8,
    U32,
    U64,
    F64,
    /// Another sample type (a header, an aiding record).
    Struct(&'static TypeSchema),
}

/// What a field's type is: an element, or an array of them (rank 1 or 2).
pub trait SchemaField {
    const ELEM: Elem;
    /// 0: a single element; 1: `[T; N]`; 2: `[[T; M]; N]`.
    const RANK: usize;
    /// The array lengths, outermost first (unused entries 0).
    const DIMS: [usize; 2];
}

macro_rules! scalar {
    ($($t:ty => $e:ident),*) => {$(
        impl SchemaField for $t {
            const ELEM: Elem = Elem::$e;
            const RANK: usize = 0;
            const DIMS: [usize; 2] = [0, 0];
        }
    )*};
}
scalar!(u8 => U8, u32 => U32, u64 => U64, f64 => F64);

impl SchemaField for Header {
    const ELEM: Elem = Elem::Struct(&HEADER);
    const RANK: usize = 0;
    const DIMS: [usize; 2] = [0, 0];
}

impl SchemaField for AidRecord {
    const ELEM: Elem = Elem::Struct(&AID_RECORD);
    const RANK: usize = 0;
    const DIMS: [usize; 2] = [0, 0];
}

impl<T: SchemaField, const N: usize> SchemaField for [T; N] {
    const ELEM: Elem = T::ELEM;
    const RANK: usize = {
        assert!(T::RANK < 2, "arrays of rank 3 are not described");
        T::RANK + 1
    };
    const DIMS: [usize; 2] = [N, T::DIMS[0]];
}

/// One field of a sample type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Field {
    pub name: &'static str,
    pub offset: usize,
    pub size: usize,
    pub elem: Elem,
    pub rank: usize,
    pub dims: [usize; 2],
}

impl Field {
    /// A field of type `F` at `offset`; the type comes from the accessor, which is never
    /// called.
    pub const fn of<S, F: SchemaField>(
        name: &'static str,
        offset: usize,
        _access: fn(&S) -> &F,
    ) -> Self {
        Self {
            name,
            offset,
            size: size_of::<F>(),
            elem: F::ELEM,
            rank: F::RANK,
            dims: F::DIMS,
        }
    }
}

/// One sample type's layout.
#[derive(Debug, Clone, Copy)]
pub struct TypeSchema {
    /// The Rust type's name (`ImuSample`), also the Python class's.
    pub name: &'static str,
    /// What the type is, in one line.
    pub summary: &'static str,
    pub size: usize,
    pub align: usize,
    pub fields: &'static [Field],
    type_name: fn() -> &'static str,
}

/// A gap or an overlap in a type's field list.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TilingError {
    pub type_name: &'static str,
    /// Where the next field was expected to start.
    pub expected_offset: usize,
    /// The field found instead (`None`: the list ended before the type's size).
    pub field: Option<&'static str>,
}

/// Types are the same when their names are (a Rust type name is unique in this crate).
impl PartialEq for TypeSchema {
    fn eq(&self, other: &Self) -> bool {
        self.name == other.name
    }
}
impl Eq for TypeSchema {}

impl TypeSchema {
    /// The versioned type name iceoryx2 matches a service on (`quadstate.ImuSample.v1`).
    pub fn type_name(&self) -> &'static str {
        (self.type_name)()
    }

    /// Whether the fields cover the type exactly, in order, without gap or overlap.
    pub fn check_tiling(&self) -> Result<(), TilingError> {
        let mut end = 0;
        for f in self.fields {
            if f.offset != end {
                return Err(TilingError {
                    type_name: self.name,
                    expected_offset: end,
                    field: Some(f.name),
                });
            }
            end = f.offset + f.size;
        }
        if end != self.size {
            return Err(TilingError {
                type_name: self.name,
                expected_offset: end,
                field: None,
            });
        }
        Ok(())
    }
}

fn type_name_of<T: ZeroCopySend>() -> &'static str {
    // SAFETY: `type_name` only returns the static string of the `#[type_name]` attribute.
    unsafe { <T as ZeroCopySend>::type_name() }
}

macro_rules! layout {
    ($const_name:ident = $t:ident, $summary:literal { $($f:ident),+ $(,)? }) => {
        pub const $const_name: TypeSchema = TypeSchema {
            name: stringify!($t),
            summary: $summary,
            size: size_of::<$t>(),
            align: align_of::<$t>(),
            fields: &[$(Field::of(stringify!($f), offset_of!($t, $f), |s: &$t| &s.$f)),+],
            type_name: type_name_of::<$t>,
        };

        impl HasSchema for $t {
            const SCHEMA: &'static TypeSchema = &$const_name;
        }
    };
}

layout!(HEADER = Header, "Common header of every sample: seq, time of validity, publish time (CLOCK_MONOTONIC ns)." {
    seq, stamp_ns, sent_ns,
});
layout!(IMU_SAMPLE = ImuSample, "One IMU sample in the IMU frame (topic imu)." {
    header, gyro_radps, accel_mps2, temperature_c, flags, _pad,
});
layout!(MOCAP_SAMPLE = MocapSample, "One motion-capture body pose in the world frame (topic mocap)." {
    header, frame, pos_world_m, world_from_body, fit_rms_m, markers_used, flags, pose_covariance,
});
layout!(LEG_STATE = LegState, "Measured leg data per leg pair, back then front (topic legs)." {
    header, angle_body_rad, length_m, length_rate_mps, angle_rate_body_radps, hip_torque_nm,
    contact, _pad,
});
layout!(LEG_COMMAND = LegCommand, "Actuator command from the gait controller (topic command)." {
    header, estimate_stamp_ns, estimate_sent_ns, hip_torque_nm, angle_target_body_rad,
    rest_length_offset_m, safe_mode, _pad,
});
layout!(STATE_ESTIMATE = StateEstimate, "The estimator's body state, one per IMU sample (topics estimate, estimate/smoothed)." {
    header, world_from_body, pos_world_m, vel_world_mps, gyro_body_radps, gyro_bias_radps,
    accel_bias_mps2, cov_diag, imu_seq, mocap_seq, legs_seq, compute_ns, flags, resets, rejected,
});
layout!(HEALTH = Health, "Health of one process, 10 Hz and on every change (topics health/<role>)." {
    header, role, last_reject_reason, _pad, flags, cycles, published, rejected_inputs,
    deadline_misses, overruns, dead_nodes_swept, role_words, latency_ns, compute_ns,
    rejected_by_reason,
});
layout!(AID_RECORD = AidRecord, "One aiding source's status record." {
    last_outcome, innovation_dim, _pad, innovation, nis, fused, gated, singular, not_applicable,
    last_fused_ns,
});
layout!(AIDING_STATUS = AidingStatus, "The estimator's aiding status, one record per source (topic estimator/aiding)." {
    header, sources,
});
layout!(SIM_TRUTH = SimTruth, "Ground truth of the simulated robot (topic sim/truth)." {
    header, world_from_body, pos_world_m, vel_world_mps, acc_world_mps2, gyro_body_radps,
    pitch_rad, foot_world_m, leg_angle_body_rad, leg_angle_rate_body_radps, leg_length_m,
    leg_length_rate_mps, contact, fallen, _pad,
});

/// Every sample type, each after the types it contains.
pub const TYPES: [&TypeSchema; 10] = [
    &HEADER,
    &IMU_SAMPLE,
    &MOCAP_SAMPLE,
    &LEG_STATE,
    &LEG_COMMAND,
    &STATE_ESTIMATE,
    &HEALTH,
    &AID_RECORD,
    &AIDING_STATUS,
    &SIM_TRUTH,
];

/// A group of named constants (flag bits, enum values) as a binding exports them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConstGroup {
    /// The Rust module (`imu_flags`).
    pub name: &'static str,
    /// Bit flags (combinable) or plain values.
    pub kind: ConstKind,
    pub values: ConstValues,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConstKind {
    Flags,
    Values,
}

/// A module's `ALL` table, in the module's own integer type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConstValues {
    U8(&'static [(&'static str, u8)]),
    U32(&'static [(&'static str, u32)]),
}

impl ConstValues {
    /// Name and value of each constant, in declaration order.
    pub fn iter(&self) -> impl Iterator<Item = (&'static str, u64)> + '_ {
        let (a, b) = match self {
            Self::U8(v) => (Some(v.iter().map(|(n, x)| (*n, u64::from(*x)))), None),
            Self::U32(v) => (None, Some(v.iter().map(|(n, x)| (*n, u64::from(*x))))),
        };
        a.into_iter().flatten().chain(b.into_iter().flatten())
    }
}

/// Every flag set and value set a sample's fields take, from the modules' own `ALL` tables
/// (roles, reject reasons and aiding sources have their own tables: `Role::ALL`,
/// `reject_reason::NAMES`, `aid_source::NAMES`).
pub const CONSTANTS: [ConstGroup; 5] = [
    ConstGroup {
        name: "imu_flags",
        kind: ConstKind::Flags,
        values: ConstValues::U32(imu_flags::ALL),
    },
    ConstGroup {
        name: "mocap_flags",
        kind: ConstKind::Flags,
        values: ConstValues::U32(mocap_flags::ALL),
    },
    ConstGroup {
        name: "estimate_flags",
        kind: ConstKind::Flags,
        values: ConstValues::U32(estimate_flags::ALL),
    },
    ConstGroup {
        name: "health_flags",
        kind: ConstKind::Flags,
        values: ConstValues::U32(health_flags::ALL),
    },
    ConstGroup {
        name: "aid_outcome",
        kind: ConstKind::Values,
        values: ConstValues::U8(aid_outcome::ALL),
    },
];

/// The Rust type whose layout a [`TypeSchema`] describes: what ties a topic's payload type
/// to its layout, so the two cannot be paired wrongly.
pub trait HasSchema: bytemuck::Pod {
    const SCHEMA: &'static TypeSchema;
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;

    #[test]
    fn the_fields_of_every_type_tile_it_without_gap_or_overlap() {
        for t in TYPES {
            assert_eq!(t.check_tiling(), Ok(()), "{}", t.name);
        }
    }

    #[test]
    fn a_field_list_that_misses_a_field_is_caught() {
        const WITHOUT_TEMPERATURE: [Field; 5] = [
            IMU_SAMPLE.fields[0],
            IMU_SAMPLE.fields[1],
            IMU_SAMPLE.fields[2],
            IMU_SAMPLE.fields[4],
            IMU_SAMPLE.fields[5],
        ];
        let missing_temperature = TypeSchema {
            fields: &WITHOUT_TEMPERATURE,
            ..IMU_SAMPLE
        };
        assert_eq!(
            missing_temperature.check_tiling(),
            Err(TilingError {
                type_name: "ImuSample",
                expected_offset: 24 + 48,
                field: Some("flags"),
            })
        );
        let missing_last = TypeSchema {
            fields: &IMU_SAMPLE.fields[..5],
            ..IMU_SAMPLE
        };
        assert_eq!(
            missing_last.check_tiling(),
            Err(TilingError {
                type_name: "ImuSample",
                expected_offset: 84,
                field: None,
            })
        );
    }

    #[test]
    fn arrays_carry_their_element_and_dimensions() {
        let cov = MOCAP_SAMPLE.fields[7];
        assert_eq!(cov.name, "pose_covariance");
        assert_eq!(
            (cov.elem, cov.rank, cov.dims, cov.size),
            (Elem::F64, 2, [6, 6], 288)
        );
        let sources = AIDING_STATUS.fields[1];
        assert_eq!(sources.elem, Elem::Struct(&AID_RECORD));
        assert_eq!((sources.rank, sources.dims[0]), (1, aid_source::COUNT));
        assert_eq!(IMU_SAMPLE.fields[0].elem, Elem::Struct(&HEADER));
    }

    #[test]
    fn the_type_names_are_the_ones_iceoryx2_matches_on() {
        assert_eq!(STATE_ESTIMATE.type_name(), "quadstate.StateEstimate.v1");
        assert_eq!(HEALTH.type_name(), "quadstate.Health.v5");
        assert_eq!(MOCAP_SAMPLE.type_name(), "quadstate.MocapSample.v2");
    }

    #[test]
    fn the_constant_tables_are_the_modules_own() {
        let est: std::vec::Vec<_> = CONSTANTS[2].values.iter().collect();
        assert!(est.contains(&("VALID", 1)));
        assert!(est.contains(&("DEGRADED", u64::from(estimate_flags::DEGRADED))));
        assert_eq!(est.len(), estimate_flags::ALL.len());
        let outcomes: std::vec::Vec<_> = CONSTANTS[4].values.iter().collect();
        assert_eq!(outcomes[2], ("GATED", u64::from(aid_outcome::GATED)));
    }

    #[test]
    fn every_type_a_type_contains_comes_before_it() {
        for (i, t) in TYPES.iter().enumerate() {
            for f in t.fields {
                if let Elem::Struct(inner) = f.elem {
                    let at = TYPES.iter().position(|x| *x == inner);
                    assert!(
                        at.is_some_and(|j| j < i),
                        "{} before {}",
                        inner.name,
                        t.name
                    );
                }
            }
        }
    }
}
