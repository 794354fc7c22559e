//! Reading MCAP files, indexed or not, whole or damaged.
//!
//! [`read_mcap`] scans the file from the start record by record (it does not need the summary),
//! decompressing each chunk and checking its CRC. A chunk that fails to decode is dropped whole and
//! reported; a truncated file yields everything before the cut. The summary, when the file has a
//! valid one, is only used to say whether the file is indexed and to compare message counts.

use std::collections::BTreeMap;

use mcap::read::{ChunkReader, LinearReader, Options};
use mcap::records::Record;

use crate::{Result, StorageError};

/// A channel of a file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChannelInfo {
    /// Channel id.
    pub id: u16,
    /// Topic.
    pub topic: String,
    /// Schema name (empty without a schema).
    pub schema_name: String,
    /// Schema encoding (`jsonschema`, ...).
    pub schema_encoding: String,
    /// Schema text (for `jsonschema`).
    pub schema: Vec<u8>,
    /// Message encoding (`json`, `cbor`, ...).
    pub message_encoding: String,
    /// Channel metadata.
    pub metadata: BTreeMap<String, String>,
}

/// One message, copied out of the file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StoredMessage {
    /// Channel id.
    pub channel: u16,
    /// Sequence number.
    pub sequence: u32,
    /// Log time (ns).
    pub log_time: u64,
    /// Payload.
    pub data: Vec<u8>,
}

/// An attachment.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AttachmentInfo {
    /// Name.
    pub name: String,
    /// Media type.
    pub media_type: String,
    /// Log time (ns).
    pub log_time: u64,
    /// Content.
    pub data: Vec<u8>,
}

/// Something wrong with a file that reading worked around.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Damage {
    /// Byte offset of the record concerned (approximate for a cut in the middle of a record).
    pub offset: u64,
    /// What was wrong and what was lost.
    pub what: String,
}

/// Everything readable in a file.
#[derive(Debug, Clone, Default)]
pub struct McapContents {
    /// Header profile.
    pub profile: String,
    /// Header library.
    pub library: String,
    /// Channels by id.
    pub channels: BTreeMap<u16, ChannelInfo>,
    /// Messages in file order.
    pub messages: Vec<StoredMessage>,
    /// Metadata records (name, map), in file order.
    pub metadata: Vec<(String, BTreeMap<String, String>)>,
    /// Attachments.
    pub attachments: Vec<AttachmentInfo>,
    /// Chunks decoded whole.
    pub chunks: usize,
    /// The file has a valid summary with a chunk index (random access possible).
    pub indexed: bool,
    /// The file ends with its footer and magic.
    pub complete: bool,
    /// Message counts per channel claimed by the summary's statistics, when present.
    pub summary_counts: Option<BTreeMap<u16, u64>>,
    /// Problems found (empty for a sound file).
    pub damage: Vec<Damage>,
}

impl McapContents {
    /// The channel with this topic.
    pub fn channel(&self, topic: &str) -> Option<&ChannelInfo> {
        self.channels.values().find(|c| c.topic == topic)
    }

    /// Messages on `topic`, in file order.
    pub fn messages_on<'a>(&'a self, topic: &str) -> impl Iterator<Item = &'a StoredMessage> + 'a {
        let id = self.channel(topic).map(|c| c.id);
        self.messages.iter().filter(move |m| Some(m.channel) == id)
    }

    /// Decodes every JSON message on `topic` as `T`.
    pub fn decode_json<T: serde::de::DeserializeOwned>(&self, topic: &str) -> Result<Vec<T>> {
        self.messages_on(topic)
            .map(|m| {
                serde_json::from_slice(&m.data).map_err(|e| StorageError::Decode {
                    topic: topic.to_string(),
                    sequence: m.sequence,
                    reason: e.to_string(),
                })
            })
            .collect()
    }

    /// Messages per channel found.
    pub fn counts(&self) -> BTreeMap<u16, u64> {
        let mut counts = BTreeMap::new();
        for m in &self.messages {
            *counts.entry(m.channel).or_insert(0) += 1;
        }
        counts
    }

    /// First and last log time over all messages (ns).
    pub fn time_range(&self) -> Option<(u64, u64)> {
        let min = self.messages.iter().map(|m| m.log_time).min()?;
        let max = self.messages.iter().map(|m| m.log_time).max()?;
        Some((min, max))
    }
}

fn record_len(record: &Record<'_>) -> u64 {
    // Opcode (1) + length (8) + body; an estimate that is exact for the records we account.
    let body = match record {
        Record::Chunk { header, data } => 8 * 4 + 4 + 4 + header.compression.len() as u64 + 8 + data.len() as u64,
        Record::Message { data, .. } => 2 + 4 + 8 + 8 + data.len() as u64,
        Record::Attachment { header, data, .. } => {
            8 + 8 + 4 + header.name.len() as u64 + 4 + header.media_type.len() as u64 + 8 + data.len() as u64 + 4
        }
        _ => 0,
    };
    9 + body
}

/// Reads every whole record of `bytes` (see the module docs).
///
/// Fails only when nothing can be read: an empty file or one that does not start with the MCAP
/// magic. Every other problem is listed in [`McapContents::damage`].
pub fn read_mcap(bytes: &[u8]) -> Result<McapContents> {
    if bytes.is_empty() {
        return Err(StorageError::Empty);
    }
    if bytes.len() < mcap::MAGIC.len() || &bytes[..mcap::MAGIC.len()] != mcap::MAGIC {
        return Err(StorageError::NotMcap);
    }
    let mut out = McapContents::default();
    match mcap::Summary::read(bytes) {
        Ok(Some(summary)) => {
            out.indexed = !summary.chunk_indexes.is_empty() || summary.stats.is_some();
            out.summary_counts =
                summary.stats.as_ref().map(|s| s.channel_message_counts.iter().map(|(k, v)| (*k, *v)).collect());
        }
        Ok(None) => {}
        Err(e) => out.damage.push(Damage { offset: 0, what: format!("no usable summary ({e}); read linearly") }),
    }
    let mut schemas: BTreeMap<u16, (String, String, Vec<u8>)> = BTreeMap::new();
    let mut pending_channels: Vec<mcap::records::Channel> = Vec::new();
    let reader = LinearReader::new_with_options(bytes, Options::IgnoreEndMagic.into())?;
    let mut offset = mcap::MAGIC.len() as u64;
    let mut saw_footer = false;
    for record in reader {
        let record = match record {
            Ok(r) => r,
            Err(e) => {
                out.damage.push(Damage { offset, what: format!("file cut or corrupt from here on: {e}") });
                break;
            }
        };
        let len = record_len(&record);
        match record {
            Record::Header(h) => {
                out.profile = h.profile;
                out.library = h.library;
            }
            Record::Schema { header, data } => {
                schemas.insert(header.id, (header.name, header.encoding, data.into_owned()));
            }
            Record::Channel(c) => pending_channels.push(c),
            Record::Message { header, data } => out.messages.push(StoredMessage {
                channel: header.channel_id,
                sequence: header.sequence,
                log_time: header.log_time,
                data: data.into_owned(),
            }),
            Record::Chunk { header, data } => {
                let mut messages = Vec::new();
                let mut chunk_schemas = Vec::new();
                let mut chunk_channels = Vec::new();
                let decoded: Result<()> = (|| {
                    for inner in ChunkReader::new(header, &data)? {
                        match inner? {
                            Record::Schema { header, data } => {
                                chunk_schemas.push((header.id, (header.name, header.encoding, data.into_owned())))
                            }
                            Record::Channel(c) => chunk_channels.push(c),
                            Record::Message { header, data } => messages.push(StoredMessage {
                                channel: header.channel_id,
                                sequence: header.sequence,
                                log_time: header.log_time,
                                data: data.into_owned(),
                            }),
                            _ => {}
                        }
                    }
                    Ok(())
                })();
                match decoded {
                    Ok(()) => {
                        out.chunks += 1;
                        schemas.extend(chunk_schemas);
                        pending_channels.extend(chunk_channels);
                        out.messages.extend(messages);
                    }
                    Err(e) => out.damage.push(Damage {
                        offset,
                        what: format!("chunk dropped ({} messages lost): {e}", messages.len().max(1)),
                    }),
                }
            }
            Record::Attachment { header, data, .. } => out.attachments.push(AttachmentInfo {
                name: header.name,
                media_type: header.media_type,
                log_time: header.log_time,
                data: data.into_owned(),
            }),
            Record::Metadata(m) => out.metadata.push((m.name, m.metadata)),
            Record::Footer(_) => saw_footer = true,
            _ => {}
        }
        offset += len;
    }
    for c in pending_channels {
        let (schema_name, schema_encoding, schema) = schemas.get(&c.schema_id).cloned().unwrap_or_default();
        out.channels.insert(
            c.id,
            ChannelInfo {
                id: c.id,
                topic: c.topic,
                schema_name,
                schema_encoding,
                schema,
                message_encoding: c.message_encoding,
                metadata: c.metadata,
            },
        );
    }
    out.complete = saw_footer && bytes.ends_with(mcap::MAGIC);
    if !out.complete && out.damage.iter().all(|d| !d.what.starts_with("file cut")) {
        out.damage.push(Damage {
            offset: bytes.len() as u64,
            what: "file ends without footer and magic (truncated or still being written)".into(),
        });
    }
    let unknown: Vec<u16> = out.messages.iter().map(|m| m.channel).filter(|c| !out.channels.contains_key(c)).collect();
    if !unknown.is_empty() {
        out.damage.push(Damage { offset: 0, what: format!("{} messages on undeclared channels", unknown.len()) });
    }
    Ok(out)
}
