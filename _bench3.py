import time, torch
torch.set_num_threads(1)
torch.manual_seed(0)
from models.two_stage import ops
pts=torch.rand(20000,3)*torch.tensor([70.,80,4])-torch.tensor([0,40,3])
def bq_b(c,p,r,k):
    n=len(p)
    d2=(c[:,0:1]-p[:,0]).square_(); d2.add_((c[:,1:2]-p[:,1]).square_()); d2.add_((c[:,2:3]-p[:,2]).square_())
    inside=d2<r*r
    key=torch.where(inside, torch.arange(n,dtype=torch.int32), torch.tensor(n,dtype=torch.int32))
    first=key.topk(min(k,n),dim=1,largest=False,sorted=True).values
    cnt=inside.sum(1).clamp(max=k)
    return first.long(), cnt
def bq_w(c,p,r,k,chunk=128):
    n=len(p); m=len(c)
    xs,perm=p[:,0].sort(stable=True)
    pp=p[perm]; perm32=perm.to(torch.int32)
    corder=c[:,0].argsort()
    r2=torch.tensor(r,dtype=p.dtype)**2
    out=torch.full((m,k),n,dtype=torch.int32); cnt=torch.zeros(m,dtype=torch.long)
    pad=r*(1+1e-5)+1e-6
    for s in range(0,m,chunk):
        ci=corder[s:s+chunk]; cc=c[ci]
        lo=int(torch.searchsorted(xs, cc[:,0].min()-pad)); hi=int(torch.searchsorted(xs, cc[:,0].max()+pad, right=True))
        if hi<=lo: continue
        q=pp[lo:hi]
        d2=(cc[:,0:1]-q[:,0]).square_(); d2.add_((cc[:,1:2]-q[:,1]).square_()); d2.add_((cc[:,2:3]-q[:,2]).square_())
        inside=d2<r2
        key=torch.where(inside, perm32[lo:hi], n)
        kk=min(k,hi-lo)
        out[ci,:kk]=key.topk(kk,dim=1,largest=False,sorted=True).values
        cnt[ci]=inside.sum(1).clamp(max=k)
    return out.long(), cnt
def t(f):
    t0=time.perf_counter(); r=f(); return time.perf_counter()-t0, r
for name,c in (("1024 random",pts[:1024]),("roi grid 100x216",ops.roi_grid_points(torch.cat([pts[:100],torch.tensor([[4.,2,1.5]]).repeat(100,1),torch.rand(100,1)*3],1),6).reshape(-1,3))):
    tb,(ib,cb)=t(lambda: bq_b(c,pts,0.8,16)); tw,(iw,cw)=t(lambda: bq_w(c,pts,0.8,16))
    v=torch.arange(16)[None]<cb[:,None]
    print(name, "dense %.2f window %.2f"%(tb,tw), torch.equal(cb,cw), torch.equal(ib[v],iw[v]), int(cb.sum()))
