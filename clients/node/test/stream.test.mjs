// node --test against a live `strm serve` (tests/clients/test_node_client.py starts one and sets):
//   STRM_GRPC_TARGET  host:port      STRM_API_KEY  a localize key
//   STRM_FRAMES       a JSON file: [{ "path": "0.jpg", "seconds": 1000, "nanos": 5 }, ...]
//   STRM_NODE_OUT     where to write the fixes, for the Python side to compare
import assert from "node:assert/strict";
import fs from "node:fs";
import path from "node:path";
import test from "node:test";

import { localizer, streamFrames, timestamp } from "../strm.mjs";

const target = process.env.STRM_GRPC_TARGET;
const apiKey = process.env.STRM_API_KEY;
const listing = process.env.STRM_FRAMES;

function frames() {
  const items = JSON.parse(fs.readFileSync(listing, "utf8"));
  return items.map((it, i) => ({
    data: fs.readFileSync(path.join(path.dirname(listing), it.path)),
    captureTime: timestamp(it.seconds, it.nanos),
    sequence: String(i + 1),
  }));
}

test("a stream gets one fix per frame, with its sequence and exact capture time", { skip: !target }, async () => {
  const client = localizer(target);
  const sent = frames();
  const results = await streamFrames(client, apiKey, sent, { prior: { lat: 48.01, lon: 11.01, accuracyM: 0 } });
  client.close();
  assert.equal(results.length, sent.length);
  results.forEach((r, i) => {
    assert.equal(r.status.code, 0, r.status.message);
    assert.equal(r.sequence, sent[i].sequence);
    assert.deepEqual([r.captureTime.seconds, r.captureTime.nanos], [sent[i].captureTime.seconds, sent[i].captureTime.nanos]);
    assert.ok(Number.isFinite(r.fix.lat) && Number.isFinite(r.fix.lon));
  });
  fs.writeFileSync(process.env.STRM_NODE_OUT, JSON.stringify(results.map((r) => [r.fix.lat, r.fix.lon])));
});

test("a snake_case key is dropped by proto-loader: the frame goes out without its capture time", { skip: !target }, async () => {
  const client = localizer(target);
  const [first] = frames();
  const results = await streamFrames(client, apiKey, [{ data: first.data, capture_time: first.captureTime, sequence: "1" }]);
  client.close();
  assert.equal(results.length, 1);
  assert.notEqual(results[0].captureTime.seconds, first.captureTime.seconds);  // the server's clock instead
});

test("a bad API key ends the stream with UNAUTHENTICATED", { skip: !target }, async () => {
  const client = localizer(target);
  await assert.rejects(streamFrames(client, "not-a-key", frames().slice(0, 1)), (err) => err.code === 16);
  client.close();
});
