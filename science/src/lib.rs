//! The science of auvnet, free of any networking: the target and sensor models, the
//! Bernoulli particle filter, and the detection-probability interface that the acoustic
//! model plugs into. The in-process engine and the distributed nodes both run this code,
//! so that they give the same numbers.
//!
//! Conventions: a target state is `[x, vx, y, vy]` in metres and metres per second; angles
//! are radians, headings counter-clockwise from the +x (east) axis; ranges are bistatic
//! (source to target to receiver) unless a name says otherwise.

pub mod acoustics;
pub mod agent;
pub mod budget;
pub mod carrier;
pub mod config;
pub mod declaration;
pub mod detection;
pub mod engine;
pub mod fastmath;
pub mod filter;
pub mod geometry;
pub mod link;
pub mod normals;
pub mod planner;
pub mod records;
pub mod rng;
pub mod scenario;
pub mod sensor;
pub mod stats;
pub mod target;
pub mod terrain;
pub mod world;

pub use config::ConfigError;
pub use declaration::declaration_scan;
pub use detection::{ConstantDetection, DetectionModel, RangeDetection};
pub use filter::{BernoulliFilter, FilterConfig, ReceiverScan, ScanEstimate};
pub use geometry::{Area, Vec2};
pub use sensor::{ArrayKind, ClutterModel, Contact, Receiver, SensorModel, SensorNoise, Side};
pub use target::{State, TargetModel};
