// A Foxglove WebSocket client for tests/test_foxglove.py, built on @foxglove/ws-protocol's
// FoxgloveClient (the npm package of the protocol's authors) over the `ws` package.
//
//   node client.js URL SPEC [TIMEOUT_S]
//
// SPEC is JSON: {"subscribe": {"/scene": 2, "/state": 3}, "holdMs": 0, "quiet": false}:
// subscribe to each listed topic once it is advertised and wait for that many messages on
// it ("quiet": decode them but print only the counts at the end: bench/loop.py). Each message
// is decoded with the schema its channel advertised (json: JSON.parse; protobuf: the
// FileDescriptorSet of the advertisement, through protobufjs). One JSON line per event on
// stdout: {"event": "serverInfo" | "advertise" | "message" | "done" | "timeout" | "error"}.
// Exits 0 when every count is met, 3 on timeout, 4 on a connection error.
"use strict";

const { FoxgloveClient } = require("@foxglove/ws-protocol");
const WebSocket = require("ws");
const protobuf = require("protobufjs");
const descriptor = require("protobufjs/ext/descriptor");

const [url, specText, timeoutText] = process.argv.slice(2);
const spec = JSON.parse(specText || "{}");
const want = spec.subscribe || {};
const timeoutMs = 1000 * Number(timeoutText || 20);

function out(obj) {
  process.stdout.write(JSON.stringify(obj) + "\n");
}

// one decoder per channel, made from its advertisement
function decoderFor(channel) {
  if (channel.encoding === "json") {
    const text = new TextDecoder();
    return (bytes) => JSON.parse(text.decode(bytes));
  }
  if (channel.encoding === "protobuf" && channel.schemaEncoding === "protobuf") {
    const fds = descriptor.FileDescriptorSet.decode(Buffer.from(channel.schema, "base64"));
    const root = protobuf.Root.fromDescriptor(fds);
    const type = root.lookupType(channel.schemaName);
    return (bytes) => type.toObject(type.decode(bytes), {
      longs: Number, enums: String, defaults: true, arrays: true,
    });
  }
  throw new Error(`no decoder for ${channel.encoding}/${channel.schemaEncoding}`);
}

// foxglove-sdk's server (0.30) speaks the v1 protocol under the name "foxglove.sdk.v1"
// (and a v1.1 with a schema table, not offered here); ws-protocol 0.7.5+ leaves the
// subprotocol to the WebSocket (foxglove/ws-protocol#916), so both names are offered
const ws = new WebSocket(url, ["foxglove.sdk.v1", FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
const client = new FoxgloveClient({ ws });
const bySub = new Map();       // subscription id -> {topic, decode}
const got = {};
for (const t of Object.keys(want)) got[t] = 0;
let finished = false;

function finish(code, event) {
  if (finished) return;
  finished = true;
  out({ event, got });
  const end = () => { client.close(); process.exit(code); };
  if (code === 0 && spec.holdMs) setTimeout(end, spec.holdMs); else end();
}

const timer = setTimeout(() => finish(3, "timeout"), timeoutMs);

client.on("error", (e) => { out({ event: "error", error: String(e && e.message || e) }); });
client.on("close", () => { clearTimeout(timer); finish(finished ? 0 : 4, "closed"); });
client.on("serverInfo", (info) => out({ event: "serverInfo", name: info.name,
                                        capabilities: info.capabilities }));
client.on("advertise", (channels) => {
  for (const ch of channels) {
    out({ event: "advertise", id: ch.id, topic: ch.topic, encoding: ch.encoding,
          schemaName: ch.schemaName, schemaEncoding: ch.schemaEncoding || null });
    if (want[ch.topic] !== undefined) {
      let decode;
      try {
        decode = decoderFor(ch);
      } catch (e) {
        out({ event: "error", topic: ch.topic, error: String(e.message) });
        continue;
      }
      bySub.set(client.subscribe(ch.id), { topic: ch.topic, decode });
    }
  }
});
client.on("message", ({ subscriptionId, data, timestamp }) => {
  const sub = bySub.get(subscriptionId);
  if (!sub || finished) return;
  const bytes = new Uint8Array(data.buffer, data.byteOffset, data.byteLength);
  let message;
  try {
    message = sub.decode(bytes);
  } catch (e) {
    out({ event: "error", topic: sub.topic, error: `undecodable: ${e.message}` });
    return;
  }
  got[sub.topic] += 1;
  if (got[sub.topic] <= want[sub.topic] && !spec.quiet) {
    out({ event: "message", topic: sub.topic, logTime: Number(timestamp), message });
  }
  if (Object.keys(want).every((t) => got[t] >= want[t])) {
    clearTimeout(timer);
    finish(0, "done");
  }
});
