// Decode every message of an MCAP file with Foxglove's own readers (@mcap/core,
// @foxglove/rosmsg, @foxglove/rosmsg2-serialization): what Foxglove Studio does with a
// rosbag2 MCAP. Prints one JSON object: per topic, its schema name, message count and the
// header stamps (ns) of the decoded messages; or {"error": ...} and exit status 1.
// Usage: NODE_PATH=<cache>/node_modules node decode_mcap.cjs FILE.mcap
'use strict';
const fs = require('fs');
const { McapStreamReader } = require('@mcap/core');
const { parse } = require('@foxglove/rosmsg');
const { MessageReader } = require('@foxglove/rosmsg2-serialization');

function main(file) {
  const reader = new McapStreamReader({ validateCrcs: true });
  reader.append(new Uint8Array(fs.readFileSync(file)));
  const schemas = new Map();
  const channels = new Map();
  const topics = {};
  let rec;
  while ((rec = reader.nextRecord()) !== undefined) {
    if (rec.type === 'Schema') {
      if (rec.encoding !== 'ros2msg') throw new Error(`schema ${rec.name}: encoding ${rec.encoding}`);
      const text = new TextDecoder().decode(rec.data);
      schemas.set(rec.id, { name: rec.name, reader: new MessageReader(parse(text, { ros2: true })) });
    } else if (rec.type === 'Channel') {
      if (rec.messageEncoding !== 'cdr') throw new Error(`${rec.topic}: encoding ${rec.messageEncoding}`);
      const schema = schemas.get(rec.schemaId);
      if (!schema) throw new Error(`${rec.topic}: no schema ${rec.schemaId}`);
      channels.set(rec.id, { topic: rec.topic, schema });
      // the summary section repeats the schemas and channels after the messages
      topics[rec.topic] = topics[rec.topic] || { schema: schema.name, count: 0, stamps_ns: [] };
    } else if (rec.type === 'Message') {
      const ch = channels.get(rec.channelId);
      if (!ch) throw new Error(`message on unknown channel ${rec.channelId}`);
      const msg = ch.schema.reader.readMessage(rec.data);
      const t = topics[ch.topic];
      t.count += 1;
      const stamp = msg.header ? msg.header.stamp : (msg.clock || null);
      if (stamp) t.stamps_ns.push(String(BigInt(stamp.sec) * 1000000000n + BigInt(stamp.nanosec)));
    }
  }
  if (!reader.done()) throw new Error('MCAP file ends inside a record');
  return topics;
}

try {
  process.stdout.write(JSON.stringify({ topics: main(process.argv[2]) }) + '\n');
} catch (err) {
  process.stdout.write(JSON.stringify({ error: String(err && err.stack || err) }) + '\n');
  process.exit(1);
}
