"""Stage 2: UNet DDPMs on 5-channel windows: training, sampling, the DDPM controller (DESIGN §5)."""
