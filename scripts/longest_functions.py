#!/usr/bin/env python3
"""The longest functions of a source tree (brace matching on `fn` items), for the house notes.

    python3 scripts/longest_functions.py src [N]
"""
import re,sys,pathlib
root=pathlib.Path(sys.argv[1])
res=[]
for p in root.rglob('*.rs'):
    L=p.read_text().split('\n')
    i=0
    while i<len(L):
        m=re.match(r'\s*(pub(\([^)]*\))?\s+)?(unsafe\s+)?fn\s+(\w+)',L[i])
        if m and not L[i].strip().startswith('//'):
            # find opening brace
            j=i; depth=0; started=False
            while j<len(L):
                for ch in L[j]:
                    if ch=='{': depth+=1; started=True
                    elif ch=='}': depth-=1
                if started and depth==0: break
                if not started and L[j].rstrip().endswith(';'): break
                j+=1
            if started: res.append((j-i+1,str(p.relative_to(root)),m.group(4)))
            i=j+1 if started else i+1
        else: i+=1
res.sort(reverse=True)
for r in res[: int(sys.argv[2]) if len(sys.argv) > 2 else 6]:
    print(r)
