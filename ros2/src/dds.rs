//! DDS as ROS 2 speaks it, over RustDDS: ROS topic and type names mapped to DDS ones
//! (`/points` → `rt/points`, `sensor_msgs/msg/PointCloud2` →
//! `sensor_msgs::msg::dds_::PointCloud2_`), the QoS profiles ROS uses for sensors,
//! latched topics and TF, and readers and writers that carry each message as its raw
//! CDR bytes, header included, for placedb-ros to decode and encode.

use anyhow::{Context, Result};
use rustdds::no_key::{DataReader, DataWriter, Decode, DefaultDecoder, DeserializerAdapter, SerializerAdapter};
use rustdds::policy::{Durability, History, Reliability};
use rustdds::{
    DomainParticipant, Publisher, QosPolicies, QosPolicyBuilder, RepresentationIdentifier, Subscriber, TopicKind,
};

/// One message as CDR: the 4-byte encapsulation header, then the body.
pub struct Raw(pub Vec<u8>);

impl std::fmt::Debug for Raw {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Raw({} bytes)", self.0.len())
    }
}

pub struct RawAdapter;

#[derive(Clone)]
pub struct RawDecoder;

impl<'de> Decode<'de, Raw> for RawDecoder {
    type Error = std::io::Error;

    fn decode_bytes(self, body: &'de [u8], encoding: RepresentationIdentifier) -> Result<Raw, Self::Error> {
        let mut v = Vec::with_capacity(4 + body.len());
        v.extend(encoding.to_bytes());
        v.extend([0, 0]);
        v.extend(body);
        Ok(Raw(v))
    }
}

impl DeserializerAdapter<Raw> for RawAdapter {
    type Error = std::io::Error;
    type Decoded = Raw;

    fn supported_encodings() -> &'static [RepresentationIdentifier] {
        &[RepresentationIdentifier::CDR_LE, RepresentationIdentifier::CDR_BE]
    }

    fn transform_decoded(decoded: Raw) -> Raw {
        decoded
    }
}

impl DefaultDecoder<Raw> for RawAdapter {
    type Decoder = RawDecoder;
    const DECODER: RawDecoder = RawDecoder;
}

impl SerializerAdapter<Raw> for RawAdapter {
    type Error = std::io::Error;

    fn output_encoding() -> RepresentationIdentifier {
        RepresentationIdentifier::CDR_LE
    }

    fn to_bytes(value: &Raw) -> Result<rustdds::bytes::Bytes, Self::Error> {
        let body = value.0.get(4..).ok_or_else(|| std::io::Error::other("a message shorter than its CDR header"))?;
        Ok(rustdds::bytes::Bytes::copy_from_slice(body))
    }
}

/// The DDS topic of a ROS topic: `rt` and the absolute name.
pub fn topic_name(ros: &str) -> String {
    format!("rt/{}", ros.trim_start_matches('/'))
}

/// The DDS type of a ROS message type: `pkg/msg/Name` → `pkg::msg::dds_::Name_`.
pub fn type_name(ros: &str) -> String {
    match ros.rsplit_once('/') {
        Some((pkg, name)) => format!("{}::dds_::{name}_", pkg.replace('/', "::")),
        None => ros.to_string(),
    }
}

/// Sensors: best effort, keep the last few (ROS's sensor-data profile).
pub fn sensor_qos() -> QosPolicies {
    QosPolicyBuilder::new()
        .reliability(Reliability::BestEffort)
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth: 5 })
        .build()
}

/// Latched topics (/tf_static, closures): reliable and transient local, so a
/// subscriber that joins late still gets what was published.
pub fn latched_qos(depth: i32) -> QosPolicies {
    QosPolicyBuilder::new()
        .reliability(Reliability::Reliable { max_blocking_time: rustdds::Duration::from_millis(100) })
        .durability(Durability::TransientLocal)
        .history(History::KeepLast { depth })
        .build()
}

/// /tf: reliable, volatile, keep last 100 (tf2's broadcaster).
pub fn tf_qos() -> QosPolicies {
    QosPolicyBuilder::new()
        .reliability(Reliability::Reliable { max_blocking_time: rustdds::Duration::from_millis(100) })
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth: 100 })
        .build()
}

pub struct Node {
    pub participant: DomainParticipant,
    subscriber: Subscriber,
    publisher: Publisher,
}

impl Node {
    pub fn new(domain_id: u16) -> Result<Node> {
        let participant = DomainParticipant::new(domain_id)
            .map_err(|e| anyhow::anyhow!("cannot join DDS domain {domain_id}: {e:?}"))?;
        let qos = QosPolicyBuilder::new().build();
        let subscriber = participant.create_subscriber(&qos).map_err(|e| anyhow::anyhow!("{e:?}"))?;
        let publisher = participant.create_publisher(&qos).map_err(|e| anyhow::anyhow!("{e:?}"))?;
        Ok(Node { participant, subscriber, publisher })
    }

    fn topic(&self, ros_topic: &str, ros_type: &str, qos: &QosPolicies) -> Result<rustdds::Topic> {
        self.participant
            .create_topic(topic_name(ros_topic), type_name(ros_type), qos, TopicKind::NoKey)
            .map_err(|e| anyhow::anyhow!("{e:?}"))
            .with_context(|| format!("cannot create topic {ros_topic} ({ros_type})"))
    }

    pub fn reader(&self, ros_topic: &str, ros_type: &str, qos: QosPolicies) -> Result<DataReader<Raw, RawAdapter>> {
        let topic = self.topic(ros_topic, ros_type, &qos)?;
        self.subscriber
            .create_datareader_no_key::<Raw, RawAdapter>(&topic, Some(qos))
            .map_err(|e| anyhow::anyhow!("cannot subscribe {ros_topic}: {e:?}"))
    }

    pub fn writer(&self, ros_topic: &str, ros_type: &str, qos: QosPolicies) -> Result<DataWriter<Raw, RawAdapter>> {
        let topic = self.topic(ros_topic, ros_type, &qos)?;
        self.publisher
            .create_datawriter_no_key::<Raw, RawAdapter>(&topic, Some(qos))
            .map_err(|e| anyhow::anyhow!("cannot publish {ros_topic}: {e:?}"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ros_names_map_to_dds_names() {
        assert_eq!(topic_name("/points"), "rt/points");
        assert_eq!(topic_name("/b/odom"), "rt/b/odom");
        assert_eq!(type_name("sensor_msgs/msg/PointCloud2"), "sensor_msgs::msg::dds_::PointCloud2_");
        assert_eq!(type_name("placedb_msgs/msg/LoopClosure"), "placedb_msgs::msg::dds_::LoopClosure_");
    }
}
