//! Expert demonstrations: made by the project itself (nothing is downloaded from a hub), or
//! imported from files others published.

pub mod hdf5;
pub mod import;
pub mod maze;
pub mod torch_zip;

pub use import::{ImportError, SourceFormat, expert_scores, import_demos, progress_between};
pub use maze::{MazeDemoConfig, WaypointController, generate_maze_demos};
