"""What goes over the wire: topics (names, types, QoS, declared once), QoS profiles,
message ↔ core conversions and the chain's messages as CDR bytes."""
