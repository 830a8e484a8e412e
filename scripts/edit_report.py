"""One measured edit with the default model (docs/editing.md): held-out head 900003, frontal camera, the
hair brought 12 rows lower over the forehead; 100 steps. Prints the time, the target-label IoU at the
edited view and the PSNR outside the painted band.
Run: .venv/bin/python scripts/edit_report.py
"""
import time, numpy as np
from nfe_engine.engine import Engine
from nfe_engine.camera import Camera
from nfe_engine.labels import label_index
e=Engine.load('default')
f=e.generate(seed=900003, truncation=1.0)
cam=Camera.orbit(0,0)
before=e.render(f,cam,128,("labels","rgb"),jitter=False)
tgt=before["labels"].copy()
hair=label_index("hair"); skin=label_index("skin")
# hair lower on the forehead: the top rows of skin become hair
rows=np.where((tgt==skin).any(1))[0]
top=rows.min()
band=(np.arange(128)[:,None]>=top)&(np.arange(128)[:,None]<top+12)&(tgt==skin)
tgt[band]=hair
t=time.time()
g=e.edit(f,cam,tgt,steps=100)
dt=time.time()-t
after=e.render(g,cam,128,("labels","rgb"),jitter=False)
a=after["labels"]==hair; b=tgt==hair
roi=g.history[-1]["roi_pixels"]
out=~band
psnr=-10*np.log10(((after["rgb"]-before["rgb"])**2)[out].mean())
print(f"100-step edit {dt:.1f} s; hair IoU at the edited view {(a&b).sum()/(a|b).sum():.3f} (before {((before['labels']==hair)&b).sum()/((before['labels']==hair)|b).sum():.3f}); pixels matching target {(after['labels']==tgt).mean():.3f}; PSNR outside the band {psnr:.1f} dB; roi {roi}")
