name: align
version: 2
implementation: stages.align
partition: take
description: audio offset (sync channel, timecode, manual, or speech-envelope x mouth correlation), clock drift, sentence segments, per-sentence clips at the output fps and audio rate
inputs:
  raw: {stage: ingest}
  clean: {stage: clean}
parameters:
  fps: 25                     # output frame rate: 25 | 30 | 60 | 100
  audio_rate: 16000           # output WAV sample rate (Hz)
  padding_s: 0.2              # added before and after each detected sentence (not to manifest ranges)
  max_offset_ms: 1000.0       # offset search range, +-
  analysis_rate: 1000.0       # rate of the correlated envelopes (Hz)
  envelope_smooth_ms: 3.0     # Gaussian smoothing (std) of the speech envelope
  av_lag_ms: 0.0              # known lag of the sound behind the mouth, subtracted from the estimate
  refine_ms: 20.0             # +- range of the derivative-correlation refinement of the offset (0: off)
  drift_min_duration_s: 40.0  # shorter takes get no drift estimate
  drift_window_s: 15.0        # windows whose local offsets give the drift
  drift_hop_s: 2.5            # overlapping windows (the standard error counts independent ones)
  drift_search_ms: 40.0       # local search around the global offset
  drift_min_windows: 3
  max_drift_ppm: 500.0        # larger estimates are flagged and not applied
  refine_bounds: true         # half-height acoustic edges; silent first/last phonemes from the mouth motion
  motion_fraction: 0.4        # articulation edge: share of the way from rest to the pose at the sound's edge
  silent_tail_s: 0.06         # this long after the sound stops the mouth is still
  hold_fraction: 0.25         # this share of the way from rest: a silent last phoneme (glottal stop)
  vad_high: 0.6               # speech onset: share of the take's dB range above its noise floor
  vad_low: 0.5                # region edges: share of the dB range above the floor
  min_snr_db: 15.0            # dB range below which the WAV holds no speech
  min_speech_s: 0.08          # shorter regions dropped (clicks)
  merge_gap_s: 0.3            # shorter pauses never split a sentence
  sentence_gap_s: 0.5         # pauses at least this long separate sentences
  gap_ratio: 2.0              # else the sentence pauses must be this much longer than all others
  min_confidence: 0.3         # below: QA flag low_confidence
  max_audio_channels: 2       # more: InputError
  min_audio_fraction: 0.5     # WAV shorter than this share of the take: InputError
  silence_dbfs: -60.0         # WAV peak below this: InputError (silent)
  sync_audio_labels: [AUDIO, MIC, SOUND, VOICE]   # analog channels holding the audio
  sync_pulse_labels: [SYNC, TRIG, PULSE, TTL]     # analog channels holding the recorder's start pulse
  use_sync: true
outputs: [alignment.json, "*.npz", "*.wav"]
publish:
  alignment.json: "takes/{take}.alignment.json"
# the manifest fields run_item reads (in the cache key; nothing else reaches it): pipeline/engine/reads.py
reads: [take.wav, take.sentences, take.ranges, take.offset_ms]
