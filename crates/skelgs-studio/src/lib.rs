//! skelgs studio: the motion editor in the browser (docs/studio.md).
//!
//! The server renders with the skelgs rasteriser, so what the page shows is the asset's
//! exact rigid + non-rigid motion, and a thin client over SSH port forwarding receives
//! only pictures. One WebSocket per page carries view and edit messages in and JPEG
//! frames out ([`protocol`]); a newer view supersedes one not yet rendered, so a drag
//! never lags behind. Edits are [`skelgs_rig::edit::Edit`] values, the same as
//! `skelgs edit` applies, held in a [`session::Session`].

pub mod bench;
pub mod protocol;
pub mod render;
pub mod server;
pub mod session;

pub use server::{open, serve, Options, Studio};
