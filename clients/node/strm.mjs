// A minimal strm client for Node.js, from protos/ alone (no generated code).
//
//   import { localizer, streamFrames } from "./strm.mjs";
//   const client = localizer("127.0.0.1:50051");
//   const results = await streamFrames(client, apiKey, frames, { prior: { lat: 48.01, lon: 11.01 } });
//
// proto-loader turns field names into lowerCamelCase unless loaded with `keepCase: true`: with
// the default, a message is `{ captureTime: {...}, sessionId: "..." }`, and a snake_case key such
// as `capture_time` is dropped without an error. This module keeps proto-loader's default, as most
// Node code does, so every object below is camelCase.
import path from "node:path";
import { fileURLToPath } from "node:url";

import grpc from "@grpc/grpc-js";
import protoLoader from "@grpc/proto-loader";

const PROTOS = path.resolve(path.dirname(fileURLToPath(import.meta.url)), "../../protos");

export function loadApi() {
  const definition = protoLoader.loadSync(path.join(PROTOS, "strm/v1/localizer.proto"), {
    includeDirs: [PROTOS], longs: String, enums: String, defaults: true, oneofs: true,
  });
  return grpc.loadPackageDefinition(definition).strm.v1;
}

export function localizer(target) {
  const api = loadApi();
  return new api.Localizer(target, grpc.credentials.createInsecure());
}

// A JS time in seconds -> google.protobuf.Timestamp; `nanos` may be given exactly instead.
export function timestamp(seconds, nanos) {
  const s = Math.floor(seconds);
  return { seconds: String(s), nanos: nanos ?? Math.round((seconds - s) * 1e9) };
}

// Stream frames ({ data: Buffer, captureTime, sequence }) through one session: resolves to the
// results in the order sent (one per frame), or rejects with the stream's gRPC error.
export function streamFrames(client, apiKey, frames, open = {}) {
  const metadata = new grpc.Metadata();
  metadata.set("authorization", `Bearer ${apiKey}`);
  return new Promise((resolve, reject) => {
    const results = [];
    const call = client.StreamLocalize(metadata);
    call.on("data", (response) => results.push(response.result));
    call.on("error", reject);
    call.on("end", () => resolve(results));
    call.write({ open });  // the first message must be `open`
    for (const frame of frames) call.write({ frame });
    call.end();
  });
}
