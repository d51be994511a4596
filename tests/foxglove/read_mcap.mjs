// Reads an MCAP recording the way Foxglove does and prints what it found as JSON.
//
// Foxglove opens a file with @mcap/core's McapIndexedReader over a random-access readable,
// the decompress handlers of @mcap/support (WASM zstd, lz4, bz2), and decodes a protobuf
// channel with protobufjs from the schema's FileDescriptorSet (protobufjs/ext/descriptor),
// `type.toObject(type.decode(data), { defaults: true })`.
//
// Usage: node read_mcap.mjs FILE.mcap
import { open } from "node:fs/promises";

import { McapIndexedReader } from "@mcap/core";
import { FileHandleReadable } from "@mcap/nodejs";
import { loadDecompressHandlers } from "@mcap/support";
import protobufjs from "protobufjs";
import descriptor from "protobufjs/ext/descriptor/index.js";

const NS_PER_MS = 1_000_000n;

function isoDate(ns) {
  return ns === undefined ? null : new Date(Number(ns / NS_PER_MS)).toISOString();
}

// JSON has no 64-bit integers: protobufjs gives Long objects, @mcap/core gives bigint
function jsonValue(_key, value) {
  if (typeof value === "bigint") return value.toString();
  if (protobufjs.util.Long && value instanceof protobufjs.util.Long) return value.toString();
  if (value instanceof Uint8Array) return Buffer.from(value).toString("hex");
  return value;
}

function protobufType(schema) {
  const root = protobufjs.Root.fromDescriptor(descriptor.FileDescriptorSet.decode(schema.data));
  root.resolveAll();
  return root.lookupType(schema.name);
}

async function main(path) {
  const handle = await open(path, "r");
  try {
    const reader = await McapIndexedReader.Initialize({
      readable: new FileHandleReadable(handle),
      decompressHandlers: await loadDecompressHandlers(),
    });
    const stats = reader.statistics;
    const channels = {};
    const decoders = new Map();
    for (const channel of reader.channelsById.values()) {
      const schema = reader.schemasById.get(channel.schemaId);
      channels[channel.topic] = {
        messageEncoding: channel.messageEncoding,
        schemaName: schema?.name ?? null,
        schemaEncoding: schema?.encoding ?? null,
        metadata: Object.fromEntries(channel.metadata),
        summaryMessageCount: stats?.channelMessageCounts.get(channel.id) ?? null,
        messages: 0,
        failures: 0,
        firstError: null,
        first: null,
        last: null,
      };
      if (channel.messageEncoding === "protobuf" && schema?.encoding === "protobuf") {
        try {
          decoders.set(channel.id, protobufType(schema));
        } catch (err) {
          channels[channel.topic].firstError = `schema: ${err.message}`;
        }
      }
    }
    let messages = 0;
    let firstLogTime;
    let lastLogTime;
    let readError = null;
    try {
      for await (const message of reader.readMessages()) {
        messages += 1;
        firstLogTime ??= message.logTime;
        lastLogTime = message.logTime;
        const channel = reader.channelsById.get(message.channelId);
        const out = channels[channel.topic];
        out.messages += 1;
        const type = decoders.get(message.channelId);
        if (type === undefined) {
          continue;
        }
        try {
          const value = type.toObject(type.decode(message.data), { defaults: true });
          out.first ??= value;
          out.last = value;
        } catch (err) {
          out.failures += 1;
          out.firstError ??= err.message;
        }
      }
    } catch (err) {
      readError = err.message;  // what Foxglove would show instead of playing the file
    }
    const attachments = [];
    for await (const attachment of reader.readAttachments()) {
      attachments.push({ name: attachment.name, mediaType: attachment.mediaType,
                         size: attachment.data.byteLength });
    }
    const metadata = {};
    for await (const record of reader.readMetadata()) {
      metadata[record.name] = Object.fromEntries(record.metadata);
    }
    return {
      header: reader.header,
      statistics: stats === undefined ? null : {
        messageCount: stats.messageCount,
        chunkCount: stats.chunkCount,
        messageStartTime: stats.messageStartTime,
        messageEndTime: stats.messageEndTime,
        start: isoDate(stats.messageStartTime),
        end: isoDate(stats.messageEndTime),
      },
      compressions: [...new Set(reader.chunkIndexes.map((c) => c.compression))],
      messagesRead: messages,
      readError,
      firstLogTime: firstLogTime ?? null,
      lastLogTime: lastLogTime ?? null,
      channels,
      attachments,
      metadata,
    };
  } finally {
    await handle.close();
  }
}

if (process.argv.length !== 3) {
  console.error("usage: node read_mcap.mjs FILE.mcap");
  process.exit(2);
}
const result = await main(process.argv[2]);
console.log(JSON.stringify(result, jsonValue, 1));
