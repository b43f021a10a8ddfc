// Opens a run log with Foxglove's own MCAP readers and prints what it found as JSON.
//
// A finished log is read as Foxglove reads a local file: McapIndexedReader with the
// decompressors of @mcap/support. A log without a usable summary (a SIGKILLed run) is
// read as Foxglove falls back to for such a file: McapStreamReader from the start.
// Usage: node read_mcap.mjs FILE
import { open, readFile } from "node:fs/promises";
import { McapIndexedReader, McapStreamReader } from "@mcap/core";
import { FileHandleReadable } from "@mcap/nodejs";
import { loadDecompressHandlers } from "@mcap/support";

const path = process.argv[2];
const decompressHandlers = await loadDecompressHandlers();
const decoder = new TextDecoder();
const topics = {};
const compressions = new Set();
let mode;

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
  const value = JSON.parse(decoder.decode(message.data));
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
if (mode !== "indexed") {
  const stream = new McapStreamReader({ decompressHandlers, validateCrcs: true });
  stream.append(await readFile(path));
  const channels = new Map();
  const schemas = new Map();
  for (let record; (record = stream.nextRecord()); ) {
    if (record.type === "Schema") schemas.set(record.id, record);
    else if (record.type === "Channel") channels.set(record.id, record);
    else if (record.type === "Message") {
      const channel = channels.get(record.channelId);
      add(channel, schemas.get(channel.schemaId), record);
    }
  }
}
process.stdout.write(JSON.stringify({ mode, compressions: [...compressions], topics }));
