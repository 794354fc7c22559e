//! Stream file formats every mneme command reads and writes.
//!
//! * CSV: a header row of channel names, an optional first column `time` (seconds), one row per
//!   frame. Values are written in Rust's shortest round-trip form, so reading back is exact.
//! * NPY (NumPy format 1.0): a C-ordered T x D array of little-endian `f8` (written) or `f4`/`f8`
//!   (read); it carries no times, so readers need a rate.
//! * Labels (JSON, next to a stream): per-frame label indices, label names, boundary frames and
//!   times, the instances played, and the channel names. See [`StreamLabels`].

use std::io::{BufRead, Read, Write};

use serde::{Deserialize, Serialize};

use crate::error::{EvalError, Result};
use crate::stream::{SegmentTruth, Stream, StreamConfig};

/// A table of feature frames as read from a file.
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureTable {
    /// Channel names (excluding `time`).
    pub channels: Vec<String>,
    /// Frame times (s), if the file had a `time` column.
    pub times: Option<Vec<f64>>,
    /// One row per frame, `channels.len()` values each.
    pub rows: Vec<Vec<f64>>,
}

fn format_err(what: &'static str, location: impl Into<String>, reason: impl Into<String>) -> EvalError {
    EvalError::Format { what, location: location.into(), reason: reason.into() }
}

/// Writes a CSV stream: header `time,<channels…>` and one row per frame.
pub fn write_csv(mut w: impl Write, channels: &[String], times: &[f64], rows: &[Vec<f64>]) -> std::io::Result<()> {
    write!(w, "time")?;
    for c in channels {
        write!(w, ",{c}")?;
    }
    writeln!(w)?;
    for (t, row) in times.iter().zip(rows) {
        write!(w, "{t}")?;
        for v in row {
            write!(w, ",{v}")?;
        }
        writeln!(w)?;
    }
    Ok(())
}

/// Reads a CSV stream (header required; a first column named `time` becomes [`FeatureTable::times`]).
///
/// Every row must have as many fields as the header; fields must parse as numbers (`nan` and `inf`
/// parse, and are left for the consumer to count and skip). Errors name the line.
pub fn read_csv(r: impl BufRead) -> Result<FeatureTable> {
    let mut lines = r.lines().enumerate();
    let header = loop {
        match lines.next() {
            Some((i, line)) => {
                let line = line.map_err(|e| format_err("CSV", format!("line {}", i + 1), e.to_string()))?;
                if !line.trim().is_empty() {
                    break line;
                }
            }
            None => return Err(format_err("CSV", "line 1", "empty file (no header)")),
        }
    };
    let mut names: Vec<String> = header.split(',').map(|s| s.trim().to_string()).collect();
    if names.iter().any(|n| n.is_empty()) {
        return Err(format_err("CSV", "line 1", "empty channel name in the header"));
    }
    if names.iter().all(|n| n.parse::<f64>().is_ok()) {
        return Err(format_err("CSV", "line 1", "the first row is numeric: a header of channel names is required"));
    }
    let has_time = names[0].eq_ignore_ascii_case("time");
    if has_time {
        names.remove(0);
    }
    if names.is_empty() {
        return Err(format_err("CSV", "line 1", "no channels besides time"));
    }
    let width = names.len() + usize::from(has_time);
    let mut times = has_time.then(Vec::new);
    let mut rows = Vec::new();
    for (i, line) in lines {
        let line = line.map_err(|e| format_err("CSV", format!("line {}", i + 1), e.to_string()))?;
        if line.trim().is_empty() {
            continue;
        }
        let mut values = Vec::with_capacity(width);
        for (k, field) in line.split(',').enumerate() {
            let v: f64 = field.trim().parse().map_err(|_| {
                format_err(
                    "CSV",
                    format!("line {}, column {}", i + 1, k + 1),
                    format!("'{}' is not a number", field.trim()),
                )
            })?;
            values.push(v);
        }
        if values.len() != width {
            return Err(format_err(
                "CSV",
                format!("line {}", i + 1),
                format!("{} fields, the header has {width}", values.len()),
            ));
        }
        if let Some(times) = times.as_mut() {
            times.push(values.remove(0));
        }
        rows.push(values);
    }
    Ok(FeatureTable { channels: names, times, rows })
}

/// Writes a C-ordered `rows x cols` array of `f8` in NPY format 1.0.
pub fn write_npy(mut w: impl Write, rows: &[Vec<f64>]) -> Result<()> {
    let cols = rows.first().map_or(0, |r| r.len());
    if rows.iter().any(|r| r.len() != cols) {
        return Err(EvalError::Config("rows of an NPY array must all have the same length".into()));
    }
    let mut header = format!("{{'descr': '<f8', 'fortran_order': False, 'shape': ({}, {cols}), }}", rows.len());
    // Magic (6) + version (2) + header length (2) + header + '\n' is a multiple of 64.
    let unpadded = 10 + header.len() + 1;
    header.push_str(&" ".repeat((64 - unpadded % 64) % 64));
    header.push('\n');
    let io = |e: std::io::Error| EvalError::Io { path: "<npy>".into(), source: e };
    w.write_all(b"\x93NUMPY\x01\x00").map_err(io)?;
    w.write_all(&(header.len() as u16).to_le_bytes()).map_err(io)?;
    w.write_all(header.as_bytes()).map_err(io)?;
    for row in rows {
        for v in row {
            w.write_all(&v.to_le_bytes()).map_err(io)?;
        }
    }
    Ok(())
}

/// Reads a 2-D (or 1-D, as one column) C-ordered little-endian `f4`/`f8` NPY array into rows.
pub fn read_npy(mut r: impl Read) -> Result<Vec<Vec<f64>>> {
    let mut bytes = Vec::new();
    r.read_to_end(&mut bytes).map_err(|e| EvalError::Io { path: "<npy>".into(), source: e })?;
    let err = |at: usize, reason: &str| format_err("NPY", format!("byte {at}"), reason);
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(err(0, "not an NPY file (bad magic)"));
    }
    let (header_len, start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err(err(8, "truncated header length"));
            }
            (u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize, 12)
        }
        v => return Err(err(6, &format!("unsupported NPY version {v}"))),
    };
    let header = bytes.get(start..start + header_len).ok_or_else(|| err(start, "truncated header"))?;
    let header = std::str::from_utf8(header).map_err(|_| err(start, "header is not text"))?;
    let field = |key: &str| -> Option<&str> {
        let at = header.find(&format!("'{key}'"))? + key.len() + 2;
        let rest = header[at..].trim_start().strip_prefix(':')?.trim_start();
        Some(rest)
    };
    let descr = field("descr").ok_or_else(|| err(start, "no descr"))?;
    let width = if descr.starts_with("'<f8'") {
        8
    } else if descr.starts_with("'<f4'") {
        4
    } else {
        return Err(err(
            start,
            &format!("unsupported dtype {}: need '<f4' or '<f8'", descr.split(',').next().unwrap_or("")),
        ));
    };
    if field("fortran_order").is_some_and(|v| v.starts_with("True")) {
        return Err(err(start, "Fortran-ordered arrays are not supported"));
    }
    let shape = field("shape").ok_or_else(|| err(start, "no shape"))?;
    let inner = shape.strip_prefix('(').and_then(|s| s.split(')').next()).ok_or_else(|| err(start, "bad shape"))?;
    let dims: Vec<usize> = inner
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse().map_err(|_| err(start, "bad shape")))
        .collect::<Result<_>>()?;
    let (n, d) = match dims.as_slice() {
        [n] => (*n, 1),
        [n, d] => (*n, *d),
        _ => return Err(err(start, &format!("need a 1-D or 2-D array, got shape {dims:?}"))),
    };
    let data = &bytes[start + header_len..];
    let need = n.checked_mul(d).and_then(|x| x.checked_mul(width)).ok_or_else(|| err(start, "shape too large"))?;
    if data.len() < need {
        return Err(err(start + header_len + data.len(), &format!("truncated data: {} of {need} bytes", data.len())));
    }
    let value = |i: usize| -> f64 {
        let at = i * width;
        if width == 8 {
            f64::from_le_bytes(data[at..at + 8].try_into().expect("8 bytes"))
        } else {
            f32::from_le_bytes(data[at..at + 4].try_into().expect("4 bytes")) as f64
        }
    };
    Ok((0..n).map(|r| (0..d).map(|c| value(r * d + c)).collect()).collect())
}

/// Ground truth stored next to a stream file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StreamLabels {
    /// Frame rate (Hz).
    pub rate: f64,
    /// Number of frames.
    pub frames: usize,
    /// Feature channel names, in file order.
    pub channels: Vec<String>,
    /// Label names; `labels` index into it.
    pub label_names: Vec<String>,
    /// Per-frame label index.
    pub labels: Vec<usize>,
    /// Frames where a new instance begins.
    pub boundaries: Vec<usize>,
    /// The same boundaries in seconds.
    pub boundary_times: Vec<f64>,
    /// The instances played.
    pub segments: Vec<SegmentTruth>,
    /// How the stream was built.
    pub config: StreamConfig,
}

impl StreamLabels {
    /// Ground truth of a built stream.
    pub fn of(stream: &Stream, config: &StreamConfig) -> Self {
        Self {
            rate: stream.rate,
            frames: stream.len(),
            channels: stream.channels.clone(),
            label_names: stream.label_names.clone(),
            labels: stream.labels.clone(),
            boundaries: stream.boundaries.clone(),
            boundary_times: stream.boundaries.iter().map(|&b| stream.times[b]).collect(),
            segments: stream.segments.clone(),
            config: config.clone(),
        }
    }

    /// Parses a labels file, checking that it is self-consistent.
    pub fn from_json(text: &str) -> Result<Self> {
        let labels: Self = serde_json::from_str(text)
            .map_err(|e| format_err("labels", format!("line {}", e.line()), e.to_string()))?;
        if labels.labels.len() != labels.frames {
            return Err(format_err(
                "labels",
                "labels",
                format!("{} labels for {} frames", labels.labels.len(), labels.frames),
            ));
        }
        if let Some(&l) = labels.labels.iter().find(|&&l| l >= labels.label_names.len()) {
            return Err(format_err("labels", "labels", format!("label {l} has no name")));
        }
        if labels.boundaries.windows(2).any(|w| w[0] >= w[1]) || labels.boundaries.iter().any(|&b| b >= labels.frames) {
            return Err(format_err(
                "labels",
                "boundaries",
                "boundaries must be ascending frame indices within the stream",
            ));
        }
        Ok(labels)
    }
}
