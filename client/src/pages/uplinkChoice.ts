// Which encoding a page sends its voice in: Opus (WebCodecs) when the browser has it, else PCM16.
//   ?audio=pcm        force PCM16        ?opus=voip|audio|lowdelay  libopus application (default lowdelay)
//   ?kbps=24          Opus bitrate (CBR)
import { opusSupported, type OpusApplication } from '../audio/opusCodec';
import type { OpusUplinkOptions } from '../net/audioUplink';

export async function chooseUplink(params: URLSearchParams, modelRate = 16000): Promise<OpusUplinkOptions | undefined> {
  if (params.get('audio') === 'pcm') return undefined;
  const app = (params.get('opus') ?? 'lowdelay') as OpusApplication;
  const bitrate = 1000 * Number(params.get('kbps') ?? 24);
  return (await opusSupported(modelRate, bitrate, app)) ? { bitrate, application: app } : undefined;
}

export const uplinkLabel = (o: OpusUplinkOptions | undefined): string =>
  o ? `Opus ${(o.bitrate ?? 24000) / 1000} kbit/s ${o.application ?? 'lowdelay'}` : 'PCM16';
