//! `quadstate schema`: the bus's samples, constants, topics and namespace rules for other
//! languages, generated from the Rust types (`quadstate_messages::schema`,
//! `quadstate_bus::topics::all`).
//!
//! - `--python FILE` writes the Python package's `messages.py` (ctypes structures with their
//!   versioned type names, flag and enum classes, the topic table with its QoS, the namespace
//!   rules); `--check` compares instead of writing and fails when the file is out of date.
//! - `--json` prints every type's size, alignment and field offsets as the Rust compiler laid
//!   them out: what the Python layout test checks ctypes against.
//! - `--ros2msg TYPE` prints the ROS 2 message definition of `quadstate_msgs/msg/TYPE` with
//!   its dependencies, as the recorder writes it into MCAP and the bridge's payloads follow
//!   it (what a Python or ROS 2 reader of those payloads decodes with).

use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::{bail, Context};
use quadstate_bus::{topics, Namespace};
use quadstate_messages::schema::{ConstKind, Elem, Field, TypeSchema, CONSTANTS, TYPES};
use quadstate_messages::{aid_source, reject_reason, Role, RoleCounters};

#[derive(clap::Args, Debug)]
pub struct SchemaArgs {
    /// Write the Python definitions to this file (the package's `messages.py`).
    #[arg(long, value_name = "FILE", conflicts_with = "json")]
    python: Option<PathBuf>,
    /// With `--python`: do not write; fail (exit 1) if the file differs from what would be
    /// written.
    #[arg(long, requires = "python")]
    check: bool,
    /// Print the Rust layout of every type as JSON.
    #[arg(long)]
    json: bool,
    /// Print the ROS 2 message definition of this type (`StateEstimate`, or
    /// `quadstate_msgs/msg/StateEstimate`), dependencies included.
    #[arg(long, value_name = "TYPE", conflicts_with_all = ["json", "python"])]
    ros2msg: Option<String>,
}

pub fn run(args: &SchemaArgs) -> anyhow::Result<()> {
    if let Some(name) = &args.ros2msg {
        let short = name.rsplit('/').next().unwrap_or(name);
        let Some(t) = TYPES.iter().find(|t| t.name == short) else {
            bail!(
                "no message type {name:?} (one of: {})",
                TYPES.iter().map(|t| t.name).collect::<Vec<_>>().join(", ")
            );
        };
        print!("{}", quadstate_recording::codec::definition(t));
        return Ok(());
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&layout_json())?);
        return Ok(());
    }
    let Some(path) = &args.python else {
        bail!("say what to generate: --python FILE, --json or --ros2msg TYPE");
    };
    let text = python();
    if args.check {
        let on_disk = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        if on_disk != text {
            bail!(
                "{} is not what `quadstate schema --python {}` writes: a message type changed \
                 without regenerating it",
                path.display(),
                path.display()
            );
        }
        return Ok(());
    }
    std::fs::write(path, text).with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}

fn elem_name(e: Elem) -> &'static str {
    match e {
        Elem::U8 => "u8",
        Elem::U32 => "u32",
        Elem::U64 => "u64",
        Elem::F64 => "f64",
        Elem::Struct(t) => t.name,
    }
}

fn dims(f: &Field) -> &[usize] {
    &f.dims[..f.rank]
}

fn layout_json() -> serde_json::Value {
    let types: Vec<_> = TYPES
        .iter()
        .map(|t| {
            let fields: Vec<_> = t
                .fields
                .iter()
                .map(|f| {
                    serde_json::json!({
                        "name": f.name, "offset": f.offset, "size": f.size,
                        "elem": elem_name(f.elem), "dims": dims(f),
                    })
                })
                .collect();
            serde_json::json!({
                "name": t.name, "type_name": t.type_name(), "size": t.size,
                "align": t.align, "fields": fields,
            })
        })
        .collect();
    let topics: Vec<_> = topics::all()
        .iter()
        .map(|t| serde_json::json!({"name": t.name, "payload": t.payload.name, "owner": t.owner.name()}))
        .collect();
    serde_json::json!({ "types": types, "topics": topics })
}

fn ctype(f: &Field) -> String {
    let mut s = match f.elem {
        Elem::U8 => "ctypes.c_uint8".to_string(),
        Elem::U32 => "ctypes.c_uint32".to_string(),
        Elem::U64 => "ctypes.c_uint64".to_string(),
        Elem::F64 => "ctypes.c_double".to_string(),
        Elem::Struct(t) => t.name.to_string(),
    };
    // `[[T; M]; N]` is `(T * M) * N`: the innermost length first.
    for n in dims(f).iter().rev() {
        s = format!("({s} * {n})");
    }
    s
}

fn hint(f: &Field) -> String {
    let elem = match f.elem {
        Elem::F64 => "float",
        Elem::Struct(t) => t.name,
        _ => "int",
    };
    match f.rank {
        0 => elem.to_string(),
        _ => format!("ctypes.Array[Any]  # {elem} × {:?}", dims(f)),
    }
}

fn camel(snake: &str) -> String {
    snake
        .split('_')
        .map(|w| {
            let mut c = w.chars();
            match c.next() {
                Some(first) => first.to_uppercase().chain(c).collect::<String>(),
                None => String::new(),
            }
        })
        .collect()
}

fn py_str_tuple(names: &[&str]) -> String {
    let items: Vec<String> = names.iter().map(|n| format!("{n:?}")).collect();
    if items.len() == 1 {
        format!("({},)", items[0])
    } else {
        format!("({})", items.join(", "))
    }
}

/// Methods the generated classes carry beyond their fields.
fn extra_methods(t: &TypeSchema) -> &'static str {
    match t.name {
        "Health" => {
            r#"
    def role_name(self) -> Optional[str]:
        """The sender's role by name (None: a role byte no role has)."""
        try:
            return Role(self.role).wire_name
        except ValueError:
            return None

    def counters(self) -> Dict[str, int]:
        """The role's own counters by name (empty for an unknown role)."""
        name = self.role_name()
        if name is None:
            return {}
        return {n: int(self.role_words[i]) for i, n in enumerate(ROLE_COUNTERS[name])}

    def rejections(self) -> Dict[str, int]:
        """Rejected inputs since start, by reason name."""
        return {n: int(self.rejected_by_reason[i]) for i, n in enumerate(REJECT_REASON_NAMES)}

    def last_reject(self) -> Optional[RejectReason]:
        """The reason of the latest rejected input (None: none yet)."""
        if self.last_reject_reason == 0:
            return None
        return RejectReason(self.last_reject_reason - 1)
"#
        }
        "AidingStatus" => {
            r#"
    def by_source(self) -> Dict[str, AidRecord]:
        """The records by aiding source name."""
        return {n: self.sources[i] for i, n in enumerate(AID_SOURCE_NAMES)}
"#
        }
        "StateEstimate" => {
            r#"
    def is_valid(self) -> bool:
        """Whether the estimate may be used for control (flag VALID)."""
        return bool(self.flags & EstimateFlags.VALID)
"#
        }
        _ => "",
    }
}

/// The Python module, deterministic (the test compares it byte for byte).
pub fn python() -> String {
    let mut o = String::new();
    let w = &mut o;
    // Writing to a String cannot fail.
    let _ = writeln!(
        w,
        r#""""The samples of the quadstate bus as ctypes structures, with their flags, enums, topics
and namespace rules.

Generated by `quadstate schema --python python/quadstate/messages.py` from the Rust message
types: do not edit. A test fails when this file is not what that command writes, and another
checks every size, alignment and field offset here against the Rust layout.
"""

from __future__ import annotations

import ctypes
import enum
from typing import Any, Dict, NamedTuple, Optional, Tuple, Type

GRAVITY_MPS2 = {:?}
MAX_MARKERS = {}"#,
        quadstate_messages::GRAVITY_MPS2,
        quadstate_messages::MAX_MARKERS
    );

    // Constants first: the classes' methods use them.
    for g in CONSTANTS {
        let (base, doc) = match g.kind {
            ConstKind::Flags => ("enum.IntFlag", "Bits"),
            ConstKind::Values => ("enum.IntEnum", "Values"),
        };
        let _ = writeln!(w, "\n\nclass {}({base}):", camel(g.name));
        let _ = writeln!(w, "    \"\"\"{doc} of `{}`.\"\"\"\n", g.name);
        for (n, v) in g.values.iter() {
            let _ = writeln!(w, "    {n} = {v}");
        }
    }
    let _ = writeln!(
        w,
        "\n\nclass Role(enum.IntEnum):\n    \"\"\"The process roles (`Health.role`, `health/<role>`).\"\"\"\n"
    );
    for r in Role::ALL {
        let _ = writeln!(w, "    {} = {}", r.name().to_uppercase(), r as u8);
    }
    let _ = writeln!(
        w,
        "\n    @property\n    def wire_name(self) -> str:\n        \"\"\"The role's name in topics and process names.\"\"\"\n        return ROLE_NAMES[self]"
    );
    let _ = writeln!(
        w,
        "\n\nclass Leg(enum.IntEnum):\n    \"\"\"Leg pair indices of the per-leg arrays.\"\"\"\n\n    BACK = {}\n    FRONT = {}",
        quadstate_messages::LEG_BACK,
        quadstate_messages::LEG_FRONT
    );
    let role_names: Vec<String> = Role::ALL
        .iter()
        .map(|r| format!("Role.{}: {:?}", r.name().to_uppercase(), r.name()))
        .collect();
    let _ = writeln!(
        w,
        "\n\nROLE_NAMES: Dict[Role, str] = {{{}}}",
        role_names.join(", ")
    );
    let counters: Vec<String> = Role::ALL
        .iter()
        .map(|r| {
            format!(
                "    {:?}: {},",
                r.name(),
                py_str_tuple(RoleCounters::names(*r))
            )
        })
        .collect();
    let _ = writeln!(
        w,
        "\n# Each role's own counters in `Health.role_words`, in word order.\nROLE_COUNTERS: Dict[str, Tuple[str, ...]] = {{\n{}\n}}",
        counters.join("\n")
    );
    let _ = writeln!(
        w,
        "\nREJECT_REASON_NAMES: Tuple[str, ...] = {}",
        py_str_tuple(&reject_reason::NAMES)
    );
    let _ = writeln!(
        w,
        "\n\nclass RejectReason(enum.IntEnum):\n    \"\"\"Why an input was rejected: the index into `Health.rejected_by_reason`.\"\"\"\n"
    );
    for (i, n) in reject_reason::NAMES.iter().enumerate() {
        let _ = writeln!(w, "    {} = {i}", n.to_uppercase());
    }
    let _ = writeln!(
        w,
        "\n\nAID_SOURCE_NAMES: Tuple[str, ...] = {}",
        py_str_tuple(&aid_source::NAMES)
    );
    let _ = writeln!(
        w,
        "\n\nclass AidSource(enum.IntEnum):\n    \"\"\"The estimator's aiding sources: the index into `AidingStatus.sources`.\"\"\"\n"
    );
    for (i, n) in aid_source::NAMES.iter().enumerate() {
        let _ = writeln!(w, "    {} = {i}", n.to_uppercase());
    }

    for t in TYPES {
        let _ = writeln!(w, "\n\nclass {}(ctypes.Structure):", t.name);
        let _ = writeln!(w, "    \"\"\"{}\"\"\"\n", t.summary);
        let _ = writeln!(w, "    _fields_ = [");
        for f in t.fields {
            let _ = writeln!(w, "        ({:?}, {}),", f.name, ctype(f));
        }
        let _ = writeln!(w, "    ]");
        for f in t.fields {
            let _ = writeln!(w, "    {}: {}", f.name, hint(f));
        }
        let _ = writeln!(
            w,
            "\n    TYPE_NAME = {:?}\n    \"\"\"The versioned name iceoryx2 matches the service's payload on.\"\"\"\n    SIZE = {}\n    ALIGN = {}",
            t.type_name(),
            t.size,
            t.align
        );
        let _ = writeln!(
            w,
            "\n    @classmethod\n    def type_name(cls) -> str:\n        \"\"\"The versioned type name (what the iceoryx2 binding asks a payload type for).\"\"\"\n        return cls.TYPE_NAME"
        );
        let _ = write!(w, "{}", extra_methods(t));
    }

    let _ = writeln!(
        w,
        r#"

# ctypes must lay every structure out as the Rust compiler did; a mismatch here is a broken
# build of this package, not something to run with.
for _t in ({}):
    if ctypes.sizeof(_t) != _t.SIZE or ctypes.alignment(_t) != _t.ALIGN:
        raise ImportError(
            f"{{_t.__name__}}: ctypes lays it out in {{ctypes.sizeof(_t)}} bytes aligned to "
            f"{{ctypes.alignment(_t)}}, Rust in {{_t.SIZE}} aligned to {{_t.ALIGN}}"
        )
"#,
        TYPES.iter().map(|t| t.name).collect::<Vec<_>>().join(", ")
    );

    let _ = writeln!(
        w,
        r#"
class Qos(NamedTuple):
    """A topic's quality of service, requested exactly as the Rust processes request it."""

    subscriber_buffer: int
    history: int
    max_publishers: int
    max_subscribers: int
    max_nodes: int


class Topic(NamedTuple):
    """A service of the process set: its name, payload type, QoS and the role that
    publishes it."""

    name: str
    payload: Type[ctypes.Structure]
    qos: Qos
    owner: Role


TOPICS: Dict[str, Topic] = {{"#
    );
    for t in topics::all() {
        let q = t.qos;
        let _ = writeln!(
            w,
            "    {:?}: Topic({:?}, {}, Qos({}, {}, {}, {}, {}), Role.{}),",
            t.name,
            t.name,
            t.payload.name,
            q.subscriber_buffer,
            q.history,
            q.max_publishers,
            q.max_subscribers,
            q.max_nodes,
            t.owner.name().to_uppercase()
        );
    }
    let _ = writeln!(w, "}}");
    let _ = writeln!(
        w,
        r#"
# Namespaces: a name of 1 to NAMESPACE_MAX_LEN characters of NAMESPACE_ALPHABET; its iceoryx2
# files start with FILE_PREFIX_START + name + FILE_PREFIX_END, its root is
# <root dir>/<name>/ (root dir DEFAULT_ROOT_DIR unless the set's `bus.root_dir` says otherwise).
NAMESPACE_MAX_LEN = {}
NAMESPACE_ALPHABET = {:?}
FILE_PREFIX_START = {:?}
FILE_PREFIX_END = {:?}
DEFAULT_ROOT_DIR = {:?}
# Publishers: at most this many samples on loan; a writer lock held by a live process, or
# every slot held, is waited for this long (dead nodes swept meanwhile). The writer lock of
# topic T is the file <root>/WRITER_LOCK_DIR/<T with '/' as '.'>.lock, flock()ed.
PUBLISHER_MAX_LOANED_SAMPLES = {}
PUBLISHER_WAIT_MS = {}
WRITER_LOCK_DIR = {:?}"#,
        Namespace::MAX_LEN,
        Namespace::ALPHABET,
        quadstate_bus::FILE_PREFIX_START,
        quadstate_bus::FILE_PREFIX_END,
        quadstate_bus::DEFAULT_ROOT_DIR,
        quadstate_bus::PUBLISHER_MAX_LOANED_SAMPLES,
        quadstate_bus::PUBLISHER_WAIT_MS,
        quadstate_bus::WRITER_LOCK_DIR,
    );
    o
}

#[cfg(test)]
mod tests {
    use super::*;
    use quadstate_messages::schema::SchemaField;

    #[test]
    fn a_rank_two_array_is_written_innermost_length_first() {
        #[repr(C)]
        struct Two {
            m: [[f64; 3]; 2],
        }
        let f = Field::of("m", 0, |s: &Two| &s.m);
        assert_eq!(ctype(&f), "((ctypes.c_double * 3) * 2)");
        assert_eq!(<[[f64; 3]; 2] as SchemaField>::DIMS, [2, 3]);
    }

    #[test]
    fn every_type_is_a_topics_payload_or_inside_one_and_every_payload_is_listed() {
        let topics = topics::all();
        for t in &topics {
            assert!(
                TYPES.contains(&t.payload),
                "{} not in TYPES",
                t.payload.name
            );
        }
        for ty in TYPES {
            let carried = topics.iter().any(|t| t.payload == ty)
                || TYPES
                    .iter()
                    .any(|o| o.fields.iter().any(|f| f.elem == Elem::Struct(ty)));
            assert!(carried, "{} is on no topic", ty.name);
        }
    }

    #[test]
    fn the_python_module_carries_every_constant_and_the_helper_methods() {
        let py = python();
        for g in CONSTANTS {
            for (n, v) in g.values.iter() {
                assert!(py.contains(&format!("    {n} = {v}\n")), "{}.{n}", g.name);
            }
        }
        assert!(py.contains("    DEGRADED = 14\n"));
        for r in Role::ALL {
            assert!(py.contains(&format!("    {} = {}\n", r.name().to_uppercase(), r as u8)));
        }
        for method in [
            "def counters(",
            "def rejections(",
            "def by_source(",
            "def is_valid(",
        ] {
            assert!(py.contains(method), "{method}");
        }
        for t in topics::all() {
            assert!(py.contains(&format!("    {:?}: Topic({:?}, ", t.name, t.name)));
        }
    }
}
