//! The rotation helpers, now in `quadstate-frames` (their own room: the live processes use
//! them without the simulator); re-exported here for the models' and tools' paths.

pub use quadstate_frames::*;
