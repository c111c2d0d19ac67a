// Reads a pcjax.mcap output the way Foxglove does, with the libraries Foxglove itself uses, and checks it:
//   node check_mcap.mjs IN.mcap OUT.mcap
// - every channel parses: JSON channels by their JSON Schema, protobuf channels by their FileDescriptorSet, built with
//   protobufjs as Foxglove's parseChannel does (google.protobuf.Timestamp read as {sec, nsec});
// - every message validates (ajv): pcjax.ObjectViewpoints against the schema in its channel, foxglove.* messages
//   against the official JSON schemas of @foxglove/schemas;
// - stamps match the input: each output message has the log time of an input image and carries that image's stamp;
// - each orientation is diag(1, -1, -1)·Rz(i)·Rx(e - 90°)·Rz(-a) (computed here from the angles), and each
//   FrameTransform's rotation is its object's orientation.
// Prints one JSON line of counts; exits 1 with the failures listed.
import { open } from "node:fs/promises";
import { createRequire } from "node:module";

import { McapIndexedReader } from "@mcap/core";
import { decompress } from "fzstd";

const require = createRequire(import.meta.url);
const protobufjs = require("protobufjs");
const descriptor = require("protobufjs/ext/descriptor");
const Ajv = require("ajv");
const Ajv2020 = require("ajv/dist/2020");
const foxgloveSchemas = require("@foxglove/schemas/jsonschema");

const failures = [];
const fail = (text) => {
  if (failures.length < 50) failures.push(text);
};

async function openIndexed(path) {
  const handle = await open(path, "r");
  const { size } = await handle.stat();
  const readable = {
    size: async () => BigInt(size),
    read: async (offset, length) => {
      const buffer = new Uint8Array(Number(length));
      await handle.read(buffer, 0, Number(length), Number(offset));
      return buffer;
    },
  };
  const decompressHandlers = { zstd: (data, size) => decompress(data, new Uint8Array(Number(size))) };
  handles.push(handle);
  return McapIndexedReader.Initialize({ readable, decompressHandlers });
}

const handles = [];

function fixTimeType(type) {
  // as Foxglove's parseChannel: {seconds: int64, nanos} -> {sec, nsec}
  if (!(type instanceof protobufjs.Type)) return;
  type.setup();
  const toObject = type.toObject;
  type.toObject = (message, options) => {
    const result = toObject.call(type, message, options);
    return { sec: Number(result.seconds), nsec: result.nanos };
  };
}

function parser(channel, schema) {
  if (channel.messageEncoding === "json") {
    if (schema.encoding !== "jsonschema") throw new Error(`json channel with a ${schema.encoding} schema`);
    const jsonSchema = JSON.parse(new TextDecoder().decode(schema.data));
    const ajv = jsonSchema.$schema?.includes("2020-12") ? new Ajv2020({ allErrors: true }) : new Ajv({ allErrors: true });
    return { decode: (data) => JSON.parse(new TextDecoder().decode(data)), own: ajv.compile(jsonSchema) };
  }
  if (channel.messageEncoding === "protobuf") {
    if (schema.encoding !== "protobuf") throw new Error(`protobuf channel with a ${schema.encoding} schema`);
    const root = protobufjs.Root.fromDescriptor(descriptor.FileDescriptorSet.decode(schema.data));
    root.resolveAll();
    fixTimeType(root.lookup(".google.protobuf.Timestamp"));
    const type = root.lookupType(schema.name);
    const options = { defaults: true, longs: Number, enums: Number, arrays: true, bytes: String };
    return { decode: (data) => type.toObject(type.decode(data), options) };
  }
  throw new Error(`message encoding ${channel.messageEncoding}`);
}

const officialAjv = new Ajv({ allErrors: true, strict: false });
const official = {};
function officialValidator(name) {
  const key = name.replace(/^foxglove\./, "");
  if (!name.startsWith("foxglove.") || !foxgloveSchemas[key]) return undefined;
  official[name] ??= officialAjv.compile(foxgloveSchemas[key]);
  return official[name];
}

const ns = (t) => BigInt(t.sec) * 1_000_000_000n + BigInt(t.nsec);

function rotation(a, e, i) {
  // R = Rz(i)·Rx(e - 90°)·Rz(-a), then diag(1, -1, -1): the object's rotation in the optical frame
  const rad = Math.PI / 180;
  const rz = (t) => [[Math.cos(t), -Math.sin(t), 0], [Math.sin(t), Math.cos(t), 0], [0, 0, 1]];
  const t = (e - 90) * rad;
  const rx = [[1, 0, 0], [0, Math.cos(t), -Math.sin(t)], [0, Math.sin(t), Math.cos(t)]];
  const mul = (p, q) => p.map((row) => q[0].map((_, c) => row.reduce((s, v, k) => s + v * q[k][c], 0)));
  const r = mul(mul(rz(i * rad), rx), rz(-a * rad));
  return [r[0], r[1].map((v) => -v), r[2].map((v) => -v)];
}

function quaternionMatrix({ x, y, z, w }) {
  return [
    [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
    [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
    [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
  ];
}

function maxDifference(p, q) {
  return Math.max(...p.flat().map((v, k) => Math.abs(v - q.flat()[k])));
}

async function inputStamps(path) {
  // log time -> stamp (ns) of the input's image messages (foxglove.CompressedImage or ROS 2 headers are not
  // needed here: the test writes foxglove.CompressedImage)
  const reader = await openIndexed(path);
  const stamps = new Map();
  const parsers = new Map();
  for await (const message of reader.readMessages()) {
    const channel = reader.channelsById.get(message.channelId);
    const schema = reader.schemasById.get(channel.schemaId);
    if (schema?.name !== "foxglove.CompressedImage") continue;
    if (!parsers.has(channel.id)) parsers.set(channel.id, parser(channel, schema));
    const image = parsers.get(channel.id).decode(message.data);
    stamps.set(message.logTime, ns(image.timestamp));
  }
  return stamps;
}

const [inputPath, outputPath] = process.argv.slice(2);
const stamps = await inputStamps(inputPath);
const reader = await openIndexed(outputPath);
const parsers = new Map();
for (const channel of reader.channelsById.values()) {
  const schema = reader.schemasById.get(channel.schemaId);
  try {
    parsers.set(channel.id, { ...parser(channel, schema), schema: schema.name, official: officialValidator(schema.name) });
    if (schema.name.startsWith("foxglove.") && !parsers.get(channel.id).official) fail(`${schema.name}: no official schema`);
  } catch (error) {
    fail(`channel ${channel.topic} does not parse: ${error}`);
  }
}

const counts = { channels: reader.channelsById.size, messages: 0, objects: 0, transforms: 0 };
const orientations = new Map(); // log time -> [quaternion of each object]
const transforms = [];
for await (const message of reader.readMessages()) {
  const channel = reader.channelsById.get(message.channelId);
  const found = parsers.get(channel.id);
  if (!found) continue;
  counts.messages += 1;
  const where = `${channel.topic} at ${message.logTime}`;
  let decoded;
  try {
    decoded = found.decode(message.data);
  } catch (error) {
    fail(`${where}: does not decode: ${error}`);
    continue;
  }
  for (const validate of [found.own, found.official].filter(Boolean)) {
    if (!validate(decoded)) fail(`${where}: ${found.schema}: ${JSON.stringify(validate.errors.slice(0, 3))}`);
  }
  const stamp = stamps.get(message.logTime);
  if (stamp === undefined) {
    fail(`${where}: no input image has this log time`);
    continue;
  }
  const carried = {
    "pcjax.ObjectViewpoints": () => [decoded.header.stamp, decoded.timestamp],
    "foxglove.ImageAnnotations": () => [decoded.timestamp, ...decoded.points.map((p) => p.timestamp), ...decoded.texts.map((t) => t.timestamp)],
    "foxglove.CompressedImage": () => [decoded.timestamp],
    "foxglove.FrameTransforms": () => decoded.transforms.map((t) => t.timestamp),
  }[found.schema];
  if (!carried) fail(`${where}: unexpected schema ${found.schema}`);
  else if (carried().some((t) => ns(t) !== stamp)) fail(`${where}: stamps ${JSON.stringify(carried())} are not ${stamp}`);
  if (found.schema === "pcjax.ObjectViewpoints") {
    orientations.set(message.logTime, decoded.objects.map((o) => o.orientation));
    for (const o of decoded.objects) {
      counts.objects += 1;
      const difference = maxDifference(quaternionMatrix(o.orientation), rotation(o.azimuth, o.elevation, o.inplane_rotation));
      if (!(difference < 1e-6)) fail(`${where}: orientation is ${difference} from the optical-frame rotation`);
      if (o.orientation.w < 0) fail(`${where}: w < 0`);
    }
  }
  if (found.schema === "foxglove.FrameTransforms") transforms.push([message.logTime, decoded.transforms, where]);
}
for (const [logTime, items, where] of transforms) {
  const wanted = orientations.get(logTime) ?? [];
  if (items.length !== wanted.length) fail(`${where}: ${items.length} transforms for ${wanted.length} objects`);
  items.forEach((t, k) => {
    counts.transforms += 1;
    const xyzw = (q) => [["x", "y", "z", "w"].map((c) => q[c])];
    if (wanted[k] && maxDifference(xyzw(t.rotation), xyzw(wanted[k])) > 1e-12)
      fail(`${where}: transform ${k} rotation ${JSON.stringify(t.rotation)} is not the orientation`);
  });
}
await Promise.all(handles.map((handle) => handle.close()));
console.log(JSON.stringify({ ...counts, failures }));
process.exit(failures.length ? 1 : 0);
