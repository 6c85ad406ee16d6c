//! The MCAP form of a recording: one channel per message type (`zmpc_proto::recording`'s
//! topics), JSON messages with JSON schemas, zstd-compressed chunks.

use std::collections::{BTreeMap, HashMap};
use std::io::{Seek, Write};

use serde::Serialize;
use zmpc_proto::recording::{
    CHANNEL_COMMAND, CHANNEL_CONFIG, CHANNEL_MEASUREMENT, CHANNEL_PLANT, json_schema, schema_name,
};
use zmpc_proto::{Command, ConfigEvent, Measurement, PlantSample, decode_json};

use crate::recording::{RecordedStep, Recording, Stamped};

/// The profile written in the file's header.
const PROFILE: &str = "zmpc";

/// Why a recording could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    /// The MCAP container could not be written or read.
    #[error("MCAP: {0}")]
    Mcap(#[from] mcap::McapError),
    /// A message could not be encoded.
    #[error("cannot encode a {topic} message: {source}")]
    Encode {
        /// The message's topic.
        topic: &'static str,
        /// What went wrong.
        source: serde_json::Error,
    },
    /// A message of the file is not the JSON its topic promises.
    #[error("message {index} on {topic}: {reason}")]
    Decode {
        /// The topic.
        topic: String,
        /// The message's position in the file.
        index: usize,
        /// What was wrong with it.
        reason: String,
    },
}

/// Writes a recording as MCAP, message by message, in the order they happen.
pub struct McapWriter<W: Write + Seek> {
    writer: mcap::Writer<W>,
    channels: HashMap<&'static str, u16>,
    sequence: u32,
}

impl<W: Write + Seek> std::fmt::Debug for McapWriter<W> {
    fn fmt(&self, formatter: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        formatter
            .debug_struct("McapWriter")
            .field("messages", &self.sequence)
            .finish_non_exhaustive()
    }
}

impl<W: Write + Seek> McapWriter<W> {
    /// Starts a file on `out`.
    pub fn new(out: W) -> Result<Self, RecordingError> {
        let writer = mcap::WriteOptions::new()
            .profile(PROFILE)
            .library(concat!("zmpc-recording ", env!("CARGO_PKG_VERSION")))
            .compression(Some(mcap::Compression::Zstd))
            .create(out)?;
        Ok(Self {
            writer,
            channels: HashMap::new(),
            sequence: 0,
        })
    }

    fn channel(&mut self, topic: &'static str) -> Result<u16, RecordingError> {
        if let Some(&id) = self.channels.get(topic) {
            return Ok(id);
        }
        let (Some(name), Some(schema)) = (schema_name(topic), json_schema(topic)) else {
            unreachable!("every topic written here has a schema");
        };
        let schema_id = self.writer.add_schema(name, "jsonschema", schema.as_bytes())?;
        let id = self.writer.add_channel(schema_id, topic, "json", &BTreeMap::new())?;
        self.channels.insert(topic, id);
        Ok(id)
    }

    fn write(&mut self, topic: &'static str, at_ns: u64, message: &impl Serialize) -> Result<(), RecordingError> {
        let channel_id = self.channel(topic)?;
        let data = serde_json::to_vec(message).map_err(|source| RecordingError::Encode { topic, source })?;
        self.writer.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id,
                sequence: self.sequence,
                log_time: at_ns,
                publish_time: at_ns,
            },
            &data,
        )?;
        self.sequence = self.sequence.wrapping_add(1);
        Ok(())
    }

    /// A configuration change.
    pub fn config(&mut self, at_ns: u64, event: &ConfigEvent) -> Result<(), RecordingError> {
        self.write(CHANNEL_CONFIG, at_ns, event)
    }

    /// A Measurement.
    pub fn measurement(&mut self, at_ns: u64, measurement: &Measurement) -> Result<(), RecordingError> {
        self.write(CHANNEL_MEASUREMENT, at_ns, measurement)
    }

    /// A Command.
    pub fn command(&mut self, at_ns: u64, command: &Command) -> Result<(), RecordingError> {
        self.write(CHANNEL_COMMAND, at_ns, command)
    }

    /// The plant's true state.
    pub fn plant(&mut self, at_ns: u64, sample: &PlantSample) -> Result<(), RecordingError> {
        self.write(CHANNEL_PLANT, at_ns, sample)
    }

    /// Writes the summary and the footer, and returns the output.
    pub fn finish(mut self) -> Result<W, RecordingError> {
        self.writer.finish()?;
        Ok(self.writer.into_inner())
    }
}

/// One message of a recording, to sort by time before writing.
enum Entry<'a> {
    Config(&'a ConfigEvent),
    Measurement(&'a Measurement),
    Command(&'a Command),
    Plant(&'a PlantSample),
}

impl Recording {
    /// Writes the whole recording as MCAP, its messages ordered by log time.
    pub fn write_mcap<W: Write + Seek>(&self, out: W) -> Result<W, RecordingError> {
        let mut entries: Vec<(u64, Entry<'_>)> = Vec::with_capacity(self.configs.len() + 2 * self.steps.len());
        entries.extend(self.configs.iter().map(|c| (c.at_ns, Entry::Config(&c.message))));
        for step in &self.steps {
            entries.push((step.received_ns, Entry::Measurement(&step.measurement)));
            if let Some(command) = &step.command {
                entries.push((step.sent_ns, Entry::Command(command)));
            }
        }
        entries.extend(self.plant.iter().map(|p| (p.at_ns, Entry::Plant(&p.message))));
        // Stable: a change and a step logged in the same nanosecond keep this order.
        entries.sort_by_key(|(at_ns, _)| *at_ns);
        let mut writer = McapWriter::new(out)?;
        for (at_ns, entry) in entries {
            match entry {
                Entry::Config(event) => writer.config(at_ns, event)?,
                Entry::Measurement(measurement) => writer.measurement(at_ns, measurement)?,
                Entry::Command(command) => writer.command(at_ns, command)?,
                Entry::Plant(sample) => writer.plant(at_ns, sample)?,
            }
        }
        writer.finish()
    }

    /// Reads an MCAP recording. Each Command is paired with the Measurement of its seq
    /// logged last before it (a second one is counted in `duplicate_commands`);
    /// messages on other topics are skipped.
    pub fn from_mcap(bytes: &[u8]) -> Result<Recording, RecordingError> {
        let mut recording = Recording::default();
        // Where the step of each seq is, for pairing its Command.
        let mut step_of_seq: HashMap<u64, usize> = HashMap::new();
        for (index, message) in mcap::MessageStream::new(bytes)?.enumerate() {
            let message = message?;
            let topic = message.channel.topic.as_str();
            let decode_error = |reason: String| RecordingError::Decode {
                topic: topic.to_string(),
                index,
                reason,
            };
            let at_ns = message.log_time;
            let data = message.data.as_ref();
            match topic {
                CHANNEL_CONFIG => recording.configs.push(Stamped {
                    at_ns,
                    message: decode_json(data, usize::MAX).map_err(|error| decode_error(error.to_string()))?,
                }),
                CHANNEL_MEASUREMENT => {
                    let measurement: Measurement =
                        decode_json(data, usize::MAX).map_err(|error| decode_error(error.to_string()))?;
                    step_of_seq.insert(measurement.seq, recording.steps.len());
                    recording.steps.push(RecordedStep {
                        measurement,
                        received_ns: at_ns,
                        command: None,
                        sent_ns: 0,
                    });
                }
                CHANNEL_COMMAND => {
                    let command: Command =
                        decode_json(data, usize::MAX).map_err(|error| decode_error(error.to_string()))?;
                    match step_of_seq
                        .get(&command.seq)
                        .and_then(|&slot| recording.steps.get_mut(slot))
                    {
                        Some(step) if step.command.is_none() => {
                            step.command = Some(command);
                            step.sent_ns = at_ns;
                        }
                        // A second Command for one seq (an edge may receive two): the
                        // first is the one that was applied.
                        Some(_) => recording.duplicate_commands += 1,
                        None => return Err(decode_error(format!("no Measurement of seq {} before it", command.seq))),
                    }
                }
                CHANNEL_PLANT => recording.plant.push(Stamped {
                    at_ns,
                    message: decode_json(data, usize::MAX).map_err(|error| decode_error(error.to_string()))?,
                }),
                _ => {}
            }
        }
        Ok(recording)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use zmpc_proto::{ConfigChange, SessionConfig, SolveStatus};

    fn command(seq: u64, u: f64) -> Command {
        Command {
            seq,
            u: vec![u],
            du: vec![u],
            u_plan: vec![u, 0.0, 0.0],
            cost: 1.5,
            status: SolveStatus::Optimal,
            iterations: 3,
            active: vec![1],
            violation: 0.0,
            solve_ns: 200,
            state_estimate: None,
            slack: None,
            kkt: None,
            server: Some("ab12".to_string()),
        }
    }

    #[test]
    fn a_recording_reads_back_as_written() {
        let mut recording = Recording::default();
        recording.configs.push(Stamped {
            at_ns: 10,
            message: ConfigEvent {
                change: ConfigChange::Configure,
                config: SessionConfig::default(),
            },
        });
        for seq in 1..=3 {
            recording.steps.push(RecordedStep {
                measurement: Measurement::new(seq, vec![0.0, 0.0, 0.01 * seq as f64, 0.0], 1.0),
                received_ns: 100 * seq,
                command: Some(command(seq, -(seq as f64))),
                sent_ns: 100 * seq + 7,
            });
        }
        // At the edge a lost Command leaves a Measurement alone.
        recording.steps[1].command = None;
        recording.steps[1].sent_ns = 0;
        recording.plant.push(Stamped {
            at_ns: 150,
            message: PlantSample {
                seq: 1,
                t: 0.1,
                state: vec![0.0; 4],
                u: vec![-1.0],
                source: "optimal".to_string(),
            },
        });
        let bytes = recording
            .write_mcap(std::io::Cursor::new(Vec::new()))
            .expect("write")
            .into_inner();
        let read = Recording::from_mcap(&bytes).expect("read");
        assert_eq!(read, recording);
        assert_eq!(read.config_at(5).expect("config").np, 20);
    }

    #[test]
    fn a_command_without_its_measurement_is_refused() {
        let mut writer = McapWriter::new(std::io::Cursor::new(Vec::new())).expect("writer");
        writer.command(5, &command(9, 1.0)).expect("command");
        let bytes = writer.finish().expect("finish").into_inner();
        let error = Recording::from_mcap(&bytes).expect_err("unpaired");
        assert!(error.to_string().contains("seq 9"), "{error}");
    }
}
