# no callbacks (checkpointing off): for quick debugging runs only
