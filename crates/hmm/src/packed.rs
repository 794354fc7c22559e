//! serde helper for large `Vec<f64>` fields: a list of numbers in human-readable formats (JSON),
//! a byte string of little-endian IEEE-754 binary64 values in binary ones (CBOR), where encoding
//! each number separately costs ten times more than copying. Both read back bit for bit; the binary
//! reader also accepts a list.
//!
//! Use with `#[serde(with = "mneme_hmm::packed_f64")]`.

use serde::de::{self, SeqAccess, Visitor};
use serde::{Deserialize, Deserializer, Serializer};

/// Serialises `values` (see the module docs).
pub fn serialize<S: Serializer>(values: &[f64], s: S) -> Result<S::Ok, S::Error> {
    if s.is_human_readable() {
        s.collect_seq(values)
    } else {
        if cfg!(target_endian = "little") {
            // The in-memory layout is the wire format: no copy.
            s.serialize_bytes(bytemuck::cast_slice(values))
        } else {
            let mut bytes = vec![0u8; 8 * values.len()];
            for (chunk, v) in bytes.chunks_exact_mut(8).zip(values) {
                chunk.copy_from_slice(&v.to_le_bytes());
            }
            s.serialize_bytes(&bytes)
        }
    }
}

struct Packed;

impl<'de> Visitor<'de> for Packed {
    type Value = Vec<f64>;

    fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("a list of numbers or a byte string of little-endian f64 values")
    }

    fn visit_bytes<E: de::Error>(self, b: &[u8]) -> Result<Vec<f64>, E> {
        if !b.len().is_multiple_of(8) {
            return Err(E::invalid_length(b.len(), &"a multiple of 8 bytes"));
        }
        if cfg!(target_endian = "little") {
            // Copies (the bytes need not be aligned for f64).
            return Ok(bytemuck::pod_collect_to_vec(b));
        }
        let mut out = vec![0.0; b.len() / 8];
        for (v, c) in out.iter_mut().zip(b.chunks_exact(8)) {
            *v = f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]);
        }
        Ok(out)
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Vec<f64>, A::Error> {
        let mut out = Vec::with_capacity(seq.size_hint().unwrap_or(0).min(1 << 20));
        while let Some(v) = seq.next_element()? {
            out.push(v);
        }
        Ok(out)
    }
}

/// Deserialises what [`serialize`] wrote.
pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
    if d.is_human_readable() { Vec::<f64>::deserialize(d) } else { d.deserialize_byte_buf(Packed) }
}
