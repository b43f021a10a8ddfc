// Opens a run log with Foxglove's own MCAP readers and prints what it found as JSON.
//
// A finished log is read as Foxglove reads a local file: McapIndexedReader with the
// decompressors of @mcap/support. A log without a usable summary (a SIGKILLed run) is
// read as Foxglove falls back to for such a file: McapStreamReader from the start.
//
// Messages are decoded as Foxglove decodes them: "json" with JSON.parse; "protobuf" (the 3D
// scene, foxglove.SceneUpdate with foxglove-sdk's schema) with protobufjs from the schema
// record's FileDescriptorSet, the schema's name looked up in it, and
// google.protobuf.Timestamp/Duration given as {sec, nsec}, as Foxglove's
// parseProtobufSchema does. Any other encoding, or a schema that does not parse, fails.
// Usage: node read_mcap.mjs FILE [--order] [TOPIC...]: every message of each TOPIC is printed
// too; --order streams a finished log as well, for "backwards" (below).
import { open, readFile } from "node:fs/promises";
import { McapIndexedReader, McapStreamReader } from "@mcap/core";
import { FileHandleReadable } from "@mcap/nodejs";
import { loadDecompressHandlers } from "@mcap/support";
import protobufjs from "protobufjs";
import descriptor from "protobufjs/ext/descriptor/index.js";

const path = process.argv[2];
const args = process.argv.slice(3);
const order = args.includes("--order");
const everyMessage = new Set(args.filter((arg) => arg !== "--order"));
const decompressHandlers = await loadDecompressHandlers();
const decoder = new TextDecoder();
const topics = {};
const all = {};
const compressions = new Set();
const deserializers = new Map();
let mode;

function protobufDeserializer(schema) {
  const root = protobufjs.Root.fromDescriptor(descriptor.FileDescriptorSet.decode(schema.data));
  root.resolveAll();
  const type = root.lookupType(schema.name);
  for (const name of [".google.protobuf.Timestamp", ".google.protobuf.Duration"]) {
    const time = root.lookup(name);
    if (!(time instanceof protobufjs.Type)) continue;
    time.setup();
    const toObject = time.toObject.bind(time);
    time.toObject = (msg, options) => {
      const obj = toObject(msg, { ...options, longs: Number });
      return { sec: obj.seconds, nsec: obj.nanos };
    };
  }
  return (data) => type.toObject(type.decode(data), { defaults: true });
}

function deserializer(channel, schema) {
  let decode = deserializers.get(channel.id);
  if (decode) return decode;
  if (channel.messageEncoding === "json") {
    decode = (data) => JSON.parse(decoder.decode(data));
  } else if (channel.messageEncoding === "protobuf" && schema?.encoding === "protobuf") {
    decode = protobufDeserializer(schema);
  } else {
    throw new Error(`${channel.topic}: cannot decode ${channel.messageEncoding}`);
  }
  deserializers.set(channel.id, decode);
  return decode;
}

function add(channel, schema, message) {
  const entry = (topics[channel.topic] ??= {
    count: 0,
    schema: schema?.name ?? "",
    schema_encoding: schema?.encoding ?? "",
    schema_data: schema ? decoder.decode(schema.data) : "",
    message_encoding: channel.messageEncoding,
    first_log_time_ns: message.logTime.toString(),
    first: null,
    last: null,
  });
  const value = deserializer(channel, schema)(message.data);
  if (everyMessage.has(channel.topic)) {
    (all[channel.topic] ??= []).push({ log_time_ns: message.logTime.toString(), value });
  }
  if (entry.count === 0) entry.first = value;
  entry.last = value;
  entry.last_log_time_ns = message.logTime.toString();
  entry.count += 1;
}

const handle = await open(path, "r");
try {
  let reader;
  try {
    reader = await McapIndexedReader.Initialize({
      readable: new FileHandleReadable(handle),
      decompressHandlers,
    });
  } catch (err) {
    mode = `stream (${err.message})`;
  }
  if (reader) {
    mode = "indexed";
    for (const chunk of reader.chunkIndexes) compressions.add(chunk.compression);
    for await (const message of reader.readMessages()) {
      const channel = reader.channelsById.get(message.channelId);
      add(channel, reader.schemasById.get(channel.schemaId), message);
    }
  }
} finally {
  await handle.close();
}
// The stream pass reads the records in file order; it also counts the messages whose log
// time is below one before them in the file (what an MCAP doctor reports as
// NON_MONOTONIC_LOG_TIME). A finished log gets it too with --order.
let backwards = null;
if (mode !== "indexed" || order) {
  const stream = new McapStreamReader({ decompressHandlers, validateCrcs: true });
  stream.append(await readFile(path));
  const channels = new Map();
  const schemas = new Map();
  let latest = -1n;
  backwards = [];
  for (let record; (record = stream.nextRecord()); ) {
    if (record.type === "Schema") schemas.set(record.id, record);
    else if (record.type === "Channel") channels.set(record.id, record);
    else if (record.type === "Message") {
      const channel = channels.get(record.channelId);
      if (mode !== "indexed") add(channel, schemas.get(channel.schemaId), record);
      if (record.logTime < latest) backwards.push([channel.topic, record.logTime.toString()]);
      else latest = record.logTime;
    }
  }
}
process.stdout.write(
  JSON.stringify({ mode, compressions: [...compressions], topics, all, backwards }),
);
