// Placeholder until proto/ lands; replaced by the codec generation step.
console.log('gen-proto: proto/mouthpiece/v1/stream.proto not present yet; skipping');
