//! The channel table shared by the MCAP log and the live view ([`crate::live`]): which topic
//! and schema a record goes to, and its JSON encoding. Both sinks register the topics of
//! [`Topic::all`] and write what [`encode`] produces, so a Foxglove layout made on a log works
//! on the live view and the other way round.

use super::{json, schema};
use crate::record::Record;

/// One channel of the log, by kind (CAN channels carry their bus index).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Topic {
    /// `/can/<bus>/rx`.
    CanRx(u8),
    /// `/can/<bus>/tx`.
    CanTx(u8),
    /// `/can/<bus>/events`.
    BusEvents(u8),
    /// `/state`.
    State,
    /// `/reference`.
    Reference,
    /// `/command`.
    Command,
    /// `/nmpc`.
    Nmpc,
    /// `/safety`.
    Safety,
    /// `/udp/link`.
    Link,
    /// `/task`.
    Task,
}

impl Topic {
    /// Every topic of a log with these buses, in registration order (per bus rx, tx, events;
    /// then the rest).
    #[must_use]
    pub fn all(buses: usize) -> Vec<Self> {
        let mut v = Vec::with_capacity(buses * 3 + 7);
        for b in 0..buses {
            let b = u8::try_from(b).unwrap_or(u8::MAX);
            v.extend([Self::CanRx(b), Self::CanTx(b), Self::BusEvents(b)]);
        }
        v.extend([
            Self::State,
            Self::Reference,
            Self::Command,
            Self::Nmpc,
            Self::Safety,
            Self::Link,
            Self::Task,
        ]);
        v
    }

    /// The topic a record is written to.
    #[must_use]
    pub const fn of(r: &Record) -> Self {
        match r {
            Record::CanRx(c) => Self::CanRx(c.bus),
            Record::CanTx(c) => Self::CanTx(c.bus),
            Record::Bus(b) => Self::BusEvents(b.bus),
            Record::State(_) => Self::State,
            Record::Reference(_) => Self::Reference,
            Record::Command(_) => Self::Command,
            Record::Nmpc(_) => Self::Nmpc,
            Record::Safety(_) => Self::Safety,
            Record::Link(_) => Self::Link,
            Record::Task(_) => Self::Task,
        }
    }

    /// The bus index of a CAN topic.
    #[must_use]
    pub const fn bus(self) -> Option<u8> {
        match self {
            Self::CanRx(b) | Self::CanTx(b) | Self::BusEvents(b) => Some(b),
            _ => None,
        }
    }

    /// The topic name; `None` for a bus index with no name in `buses`.
    #[must_use]
    pub fn name(self, buses: &[String]) -> Option<String> {
        let bus = |b: u8| buses.get(usize::from(b));
        Some(match self {
            Self::CanRx(b) => format!("/can/{}/rx", bus(b)?),
            Self::CanTx(b) => format!("/can/{}/tx", bus(b)?),
            Self::BusEvents(b) => format!("/can/{}/events", bus(b)?),
            Self::State => "/state".into(),
            Self::Reference => "/reference".into(),
            Self::Command => "/command".into(),
            Self::Nmpc => "/nmpc".into(),
            Self::Safety => "/safety".into(),
            Self::Link => "/udp/link".into(),
            Self::Task => "/task".into(),
        })
    }

    /// The schema name ([`schema::names`]).
    #[must_use]
    pub const fn schema_name(self) -> &'static str {
        match self {
            Self::CanRx(_) | Self::CanTx(_) => schema::names::CAN_FRAME,
            Self::BusEvents(_) => schema::names::BUS_EVENT,
            Self::State => schema::names::STATE,
            Self::Reference => schema::names::REFERENCE,
            Self::Command => schema::names::COMMAND,
            Self::Nmpc => schema::names::NMPC,
            Self::Safety => schema::names::SAFETY,
            Self::Link => schema::names::LINK,
            Self::Task => schema::names::TASK,
        }
    }

    /// One message per control tick (the rest are events or CAN frames).
    #[must_use]
    pub const fn is_per_tick(self) -> bool {
        matches!(
            self,
            Self::State | Self::Reference | Self::Command | Self::Nmpc
        )
    }

    /// A CAN frame channel.
    #[must_use]
    pub const fn is_can_frames(self) -> bool {
        matches!(self, Self::CanRx(_) | Self::CanTx(_))
    }
}

/// Writes `r` as JSON into `out` (cleared first) and returns its topic. `bus_name` is the name
/// of the record's bus (CAN records; ignored otherwise).
pub fn encode(out: &mut String, r: &Record, bus_name: &str) -> Topic {
    out.clear();
    match r {
        Record::CanRx(c) | Record::CanTx(c) => json::can(out, c, bus_name),
        Record::Bus(b) => json::bus(out, b, bus_name),
        Record::State(s) => json::state(out, s),
        Record::Reference(s) => json::reference(out, s),
        Record::Command(s) => json::command(out, s),
        Record::Nmpc(s) => json::nmpc(out, s),
        Record::Safety(s) => json::safety(out, s),
        Record::Link(s) => json::link(out, s),
        Record::Task(s) => json::task(out, s),
    }
    Topic::of(r)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_and_schemas() {
        let buses = vec!["can0".to_string()];
        let all = Topic::all(1);
        let names: Vec<String> = all.iter().filter_map(|t| t.name(&buses)).collect();
        assert_eq!(
            names,
            [
                "/can/can0/rx",
                "/can/can0/tx",
                "/can/can0/events",
                "/state",
                "/reference",
                "/command",
                "/nmpc",
                "/safety",
                "/udp/link",
                "/task"
            ]
        );
        assert_eq!(Topic::CanRx(1).name(&buses), None);
        for t in all {
            assert!(schema::schema(t.schema_name()).is_some(), "{t:?}");
        }
    }
}
