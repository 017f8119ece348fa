#!/usr/bin/env bash
# Every dataset the shipped depth network was trained, chosen and tested on (docs/model_card.md), made again
# from seeds with this version's simulator: one command instead of the model card's scattered ones.
#   bash scripts/make_depth_data.sh [GROUP...]   GROUP: val3 train val2 test val4 train_size val5 val6
#   (default: val3 train val2 test, the shipped network's, in that order; val4, train_size, val5, val6 on request)
# Run it again after an interruption: airways and cases already complete are kept (`gabl simulate --resume`,
# `rebuild_case_priors.sh`), so it goes on where it stopped. OUT=DIR puts everything under DIR (default data).
#   val3:  data/val3_ct_20s (+ _views, 9-view priors): 8 CT-surface airways, 20 s each
#   val4:  data/val4_size_20s (+ _views): 8 CT-surface airways of adult sizes (--size-scale 0.8,1.3), 20 s each
#   val5:  data/val5_ct_20s (+ _views): 8 more CT-surface airways as val3's, other seeds (the twenty-ninth session)
#   val6:  data/val6_ct_20s (+ _views): 8 more as val3's, and data/val6_size_20s (+ _views): 8 more as val4's,
#          other seeds (the thirty-first session); data/val6_views holds both _views sets, as links
#   train_size: data/depthnet/train_size_{start,deep}: 100 CT-surface airways of adult sizes, 8 s each
#   train: data/depthnet/train_{g6,g6b,deep,deepb,ct_g6,ct_deep,start,ct_start}: 540 airways, 8 s each
#   val2:  data/val2_{procedural,deep}_60s (+ _views): 24 airways, 30 s each
#   test:  data/eval_{procedural,real}_60s (+ _v9): 4 procedural and the 7 real CT airways, 60 s each
# Deeper trees take generation 7 for an even seed and 8 for an odd one.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
out=${OUT:-data}
export OMP_WAIT_POLICY=${OMP_WAIT_POLICY:-PASSIVE}
sim=(gabl simulate --size 128 --resume --quiet)

# airways NAME SURFACE GEN FIRST LAST [SIZE]: procedural airways FIRST..LAST under $out/airways/NAME and
# their list.txt; GEN is 6, 7, 8 or "deep" (7 or 8 by the seed's parity); SIZE: --size-scale (default 1,1).
airways() {
  local name=$1 surface=$2 gen=$3 first=$4 last=$5 size=${6:-1,1} dir=$out/airways/$1 s g
  mkdir -p "$dir"
  # two at a time (JOBS): one airway is one process, and a CT surface takes seconds of one core
  for ((s = first; s <= last; s++)); do
    g=$gen; [[ $gen == deep ]] && g=$((7 + s % 2))
    [[ -f $dir/$s/meta.json ]] || echo "$s $g"
  done | xargs -r -P "${JOBS:-2}" -n 2 sh -c \
    'gabl airway generate --seed "$3" --generations "$4" --surface "$0" --size-scale "$1" --out "$2/$3" --overwrite > /dev/null' \
    "$surface" "$size" "$dir"
  seq "$first" "$last" > "$dir/list.txt.partial"
  mv "$dir/list.txt.partial" "$dir/list.txt"
}
# joined LIST NAME...: one list of the airways of several airways() folders
joined() {
  local list=$out/airways/$1; shift
  for name in "$@"; do sed "s|^|$name/|" "$out/airways/$name/list.txt"; done > "$list.partial"
  mv "$list.partial" "$list"
}
views() { bash scripts/rebuild_case_priors.sh "$out/$1" "$out/$2" --views 12x4,24x4 > /dev/null; }

make_val3() {
  airways val3 ct 6 57000 57003; airways val3b ct deep 57100 57103; joined val3_all.txt val3 val3b
  "${sim[@]}" --airways "$out/airways/val3_all.txt" --frames 600 --seed 57000 --start-s 0,60 --out "$out/val3_ct_20s"
  views val3_ct_20s val3_ct_20s_views
}
make_val4() {   # the twenty-sixth session's: adult sizes, starting in the trachea (docs/results/selection_val2.md)
  airways val4 ct 6 62000 62003 0.8,1.3; airways val4b ct deep 62100 62103 0.8,1.3; joined val4_all.txt val4 val4b
  "${sim[@]}" --airways "$out/airways/val4_all.txt" --frames 600 --seed 62000 --out "$out/val4_size_20s"
  views val4_size_20s val4_size_20s_views
}
make_val5() {   # the twenty-ninth session's: val3's recipe, fresh seeds (docs/results/selection_val2.md)
  airways val5 ct 6 64000 64003; airways val5b ct deep 64100 64103; joined val5_all.txt val5 val5b
  "${sim[@]}" --airways "$out/airways/val5_all.txt" --frames 600 --seed 64000 --start-s 0,60 --out "$out/val5_ct_20s"
  views val5_ct_20s val5_ct_20s_views
}
make_val6() {   # the thirty-first session's: val5's recipe and val4's, fresh seeds (docs/results/selection_val2.md)
  airways val6 ct 6 65000 65003; airways val6b ct deep 65100 65103; joined val6_all.txt val6 val6b
  "${sim[@]}" --airways "$out/airways/val6_all.txt" --frames 600 --seed 65000 --start-s 0,60 --out "$out/val6_ct_20s"
  views val6_ct_20s val6_ct_20s_views
  airways val6s ct 6 66000 66003 0.8,1.3; airways val6sb ct deep 66100 66103 0.8,1.3; joined val6s_all.txt val6s val6sb
  "${sim[@]}" --airways "$out/airways/val6s_all.txt" --frames 600 --seed 66000 --out "$out/val6_size_20s"
  views val6_size_20s val6_size_20s_views
  mkdir -p "$out/val6_views"
  for c in "$out"/val6_ct_20s_views/case_* "$out"/val6_size_20s_views/case_*; do
    ln -sfn "$(realpath "$c")" "$out/val6_views/$(basename "$(dirname "$c")" | cut -d_ -f2)_$(basename "$c")"
  done
}
make_train_size() {   # the twenty-sixth session's run 9
  local d=$out/depthnet
  airways size_start ct 6 63000 63059 0.8,1.3; airways size_deep ct deep 63100 63139 0.8,1.3
  "${sim[@]}" --airways "$out/airways/size_start/list.txt" --frames 240 --seed 63000 --out "$d/train_size_start"
  "${sim[@]}" --airways "$out/airways/size_deep/list.txt" --frames 240 --seed 63100 --start-s 0,60 --out "$d/train_size_deep"
}
make_train() {
  local d=$out/depthnet
  "${sim[@]}" --cases 60 --frames 240 --seed 50000 --start-s 0,60 --out "$d/train_g6"
  "${sim[@]}" --cases 60 --frames 240 --seed 50060 --start-s 0,60 --out "$d/train_g6b"
  airways deep union deep 52000 52029; airways deepb union deep 52030 52059
  "${sim[@]}" --airways "$out/airways/deep/list.txt" --frames 240 --seed 52000 --start-s 0,60 --out "$d/train_deep"
  "${sim[@]}" --airways "$out/airways/deepb/list.txt" --frames 240 --seed 52030 --start-s 0,60 --out "$d/train_deepb"
  airways ct_g6 ct 6 54000 54119; airways ct_deep ct deep 56000 56059
  "${sim[@]}" --airways "$out/airways/ct_g6/list.txt" --frames 240 --seed 54000 --start-s 0,60 --out "$d/train_ct_g6"
  "${sim[@]}" --airways "$out/airways/ct_deep/list.txt" --frames 240 --seed 56000 --start-s 0,60 --out "$d/train_ct_deep"
  "${sim[@]}" --cases 90 --frames 240 --seed 58000 --out "$d/train_start"
  "${sim[@]}" --cases 90 --surface ct --frames 240 --seed 59000 --out "$d/train_ct_start"
}
make_val2() {
  airways val2_g7 union 7 31100 31105; airways val2_g8 union 8 31106 31111
  joined val2_deep.txt val2_g7 val2_g8
  "${sim[@]}" --cases 12 --frames 900 --seed 6100 --out "$out/val2_procedural_60s"
  "${sim[@]}" --airways "$out/airways/val2_deep.txt" --frames 900 --seed 31100 --out "$out/val2_deep_60s"
  views val2_procedural_60s val2_procedural_60s_views; views val2_deep_60s val2_deep_60s_views
}
make_test() {
  "${sim[@]}" --cases 4 --frames 1800 --seed 5000 --out "$out/eval_procedural_60s"
  "${sim[@]}" --airways config/real_airways.txt --frames 1800 --seed 7000 --out "$out/eval_real_60s"
  views eval_procedural_60s eval_procedural_60s_v9; views eval_real_60s eval_real_60s_v9
}

groups=("$@"); (( ${#groups[@]} )) || groups=(val3 train val2 test)
for g in "${groups[@]}"; do   # all checked before any is made
  case $g in val3|train|val2|test|val4|train_size|val5|val6) ;;
    *) echo "make_depth_data: unknown group '$g' (val3, train, val2, test, val4, train_size, val5 or val6)" >&2; exit 2 ;; esac
done
for g in "${groups[@]}"; do
  echo "make_depth_data: $g ($(date -u '+%H:%M UTC'))"; "make_$g"
done
echo "make_depth_data: done ($(date -u '+%H:%M UTC'))"
