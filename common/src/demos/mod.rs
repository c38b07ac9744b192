//! Expert demonstrations made by the project itself (nothing is downloaded from a hub).

pub mod maze;

pub use maze::{MazeDemoConfig, WaypointController, generate_maze_demos};
