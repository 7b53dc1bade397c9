//! The actor service: action decoders turn (observation, delivered instruction, delivered CoT)
//! into a 10x7 action chunk.

pub mod decoder;
pub mod guard;
pub mod service;

pub use decoder::{decoder, decoder_from, Decoder, DecoderInput, NoWeights};
