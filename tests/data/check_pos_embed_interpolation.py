# Checks the positional-embedding interpolation formulas of shared/models/src/dinov2.rs (aa_matrix,
# bicubic_matrix, transcribed here in numpy) against torch.nn.functional.interpolate. Run with the
# reference venv of REFERENCE.md: /work/refwork/venv/bin/python tests/data/check_pos_embed_interpolation.py
# Result on 2026-12-13 (torch 2.15.0): max |diff| <= 7e-15 (antialias) and <= 3e-14 (bicubic, offset 0.1).
import torch, numpy as np, torch.nn.functional as F
def cubic_aa(x):
    a=-0.5; x=abs(x)
    if x<1: return ((a+2)*x-(a+3))*x*x+1
    if x<2: return (((x-5)*x+8)*x-4)*a
    return 0.0
def aa(nin,nout):
    s=nin/nout; sup,inv=(2*s,1/s) if s>=1 else (2.0,1.0)
    M=np.zeros((nout,nin))
    for i in range(nout):
        c=s*(i+0.5); lo=max(int(c-sup+0.5),0); hi=min(int(c+sup+0.5),nin)
        w=np.array([cubic_aa((j-c+0.5)*inv) for j in range(lo,hi)]); M[i,lo:hi]=w/w.sum()
    return M
def bic(nin,nout,scale):
    a=-0.75
    c1=lambda x: ((a+2)*x-(a+3))*x*x+1
    c2=lambda x: ((a*x-5*a)*x+8*a)*x-4*a
    M=np.zeros((nout,nin))
    for i in range(nout):
        src=scale*(i+0.5)-0.5; x0=np.floor(src); t=src-x0
        for k,wk in enumerate([c2(t+1),c1(t),c1(1-t),c2(2-t)]):
            j=int(min(max(x0-1+k,0),nin-1)); M[i,j]+=wk
    return M
torch.manual_seed(0)
g=torch.randn(1,3,37,37,dtype=torch.float64)
for (h,w) in [(9,16),(12,22),(40,50)]:
    ref=F.interpolate(g,size=(h,w),mode="bicubic",antialias=True,align_corners=False)
    ours=np.einsum("hi,cij,wj->chw",aa(37,h),g[0].numpy(),aa(37,w))
    print("aa",h,w,np.abs(ref[0].numpy()-ours).max())
    sf=((h+0.1)/37,(w+0.1)/37)
    ref=F.interpolate(g,scale_factor=sf,mode="bicubic",antialias=False,align_corners=False)
    ours=np.einsum("hi,cij,wj->chw",bic(37,h,37/(h+0.1)),g[0].numpy(),bic(37,w,37/(w+0.1)))
    print("bicubic",h,w,ref.shape, np.abs(ref[0].numpy()-ours).max())
