# scratch driver: cir estimate with small-synth's adaptive outer loops off (skip_mm=None)
import dataclasses, sys
import cir.model.pretrained as p
p.PRETRAINED["small-synth"] = dataclasses.replace(p.PRETRAINED["small-synth"], rgbd_options={})
from cir.cli import main
sys.exit(main(sys.argv[1:]))
