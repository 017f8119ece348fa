#version 330 core
// pyrender 0.1.45's mesh.frag (metallic-roughness PBR) specialised to what gabl_core.render draws:
// point lights only, vertex colours, no textures, no shadows. Same formulas and output; without
// the directional/spot light loops, texture branches and PBRInfo plumbing, and with pow(x, 5)
// multiplied out and per-material terms hoisted out of the light loop (llvmpipe runs this per pixel).
// With PROCEDURAL_ALBEDO the colour is gabl_core.render.albedo's per-fragment wall texture (its
// docstring has the formulas; albedo.ProceduralAlbedo.albedo is this without the pixel filter).

struct PointLight {
    vec3 color;
    float intensity;
    float range;
    vec3 position;
};

struct Material {
    vec3 emissive_factor;
    vec4 base_color_factor;
    float metallic_factor;
    float roughness_factor;
};

uniform Material material;
uniform PointLight point_lights[MAX_POINT_LIGHTS];
uniform int n_point_lights;
uniform vec3 cam_pos;
uniform vec3 ambient_light;

in vec3 frag_position;
in vec3 frag_normal;
#ifdef COLOR_0_LOC
in vec4 color_multiplier;
#endif

#ifdef PROCEDURAL_ALBEDO
in vec2 uv_0;  // (ring arc length mm, ring weight)
uniform vec3 albedo_base;
uniform float texture_strength;
uniform int n_texture_waves;
uniform vec4 waves[MAX_WAVES];  // xyz: wave vector (rad/mm), w: phase
uniform float amps[MAX_WAVES];
uniform int n_vessels;
uniform int n_vessel_waves;
uniform float vessel_weights[MAX_VESSELS];
uniform float vessel_width;
uniform vec3 vessel_rgb;
uniform float ring_frequency;
uniform float ring_strength;
uniform vec3 ring_rgb;

// The filtered sum of waves [lo, hi) at p. A cosine whose phase moves by (wx, wy) a pixel, seen
// through a Gaussian pixel of sigma SIGMA_PX, keeps exp(-sigma^2 (wx^2 + wy^2) / 2) of its amplitude.
float wave_sum(int lo, int hi, vec3 p, vec3 dpdx, vec3 dpdy)
{
    float s = 0.0;
    for (int j = lo; j < hi; j++) {
        float wx = dot(waves[j].xyz, dpdx);
        float wy = dot(waves[j].xyz, dpdy);
        s += amps[j] * exp(-0.5 * SIGMA_PX * SIGMA_PX * (wx * wx + wy * wy)) * cos(dot(waves[j].xyz, p) + waves[j].w);
    }
    return s;
}

vec3 procedural_albedo()
{
    vec3 dpdx = dFdx(frag_position);
    vec3 dpdy = dFdy(frag_position);
    vec3 rgb = albedo_base * (1.0 + texture_strength * tanh(wave_sum(0, n_texture_waves, frag_position, dpdx, dpdy)));
    // Rings: the band, faded to its mean as its period nears the pixel.
    float ws = ring_frequency * length(vec2(dFdx(uv_0.x), dFdy(uv_0.x)));
    float band = clamp(1.6 * cos(ring_frequency * uv_0.x) - 0.3, 0.0, 1.0);
    band = mix(RING_BAND_MEAN, band, exp(-0.5 * SIGMA_PX * SIGMA_PX * ws * ws));
    rgb = mix(rgb, ring_rgb, ring_strength * band * uv_0.y);
    // Vessels: a Gaussian line of f; filtered, it widens by the pixel's share of f and keeps its integral.
    for (int i = 0; i < n_vessels; i++) {
        int lo = n_texture_waves + i * n_vessel_waves;
        float f = wave_sum(lo, lo + n_vessel_waves, frag_position, dpdx, dpdy);
        vec2 df = vec2(dFdx(f), dFdy(f));  // f's change a pixel
        float w2 = vessel_width * vessel_width + 2.0 * SIGMA_PX * SIGMA_PX * dot(df, df);
        float line = vessel_weights[i] * vessel_width * inversesqrt(w2) * exp(-f * f / w2);
        rgb = mix(rgb, vessel_rgb, line);
    }
    return clamp(rgb, 0.0, 1.0);
}
#endif

out vec4 frag_color;

const float PI = 3.141592653589793;
const float min_roughness = 0.04;

void main()
{
    float roughness = clamp(material.roughness_factor, min_roughness, 1.0);
    float metallic = clamp(material.metallic_factor, 0.0, 1.0);
    vec4 base_color = material.base_color_factor;
    vec3 c_diff = base_color.rgb * (1.0 - min_roughness) * (1.0 - metallic);
    vec3 f0 = mix(vec3(min_roughness), base_color.rgb, metallic);
    // Smith (k) and GGX (a^2) terms of pyrender's geometric_occlusion / microfacet_distribution.
    float r1 = roughness + 1.0;
    float k = r1 * r1 / 8.0;
    float a = roughness * roughness;
    float a2 = a * a;

    vec3 n = normalize(frag_normal);
    vec3 v = normalize(cam_pos - frag_position);
    vec3 color = vec3(0.0);
    for (int i = 0; i < n_point_lights; i++) {
        vec3 d = point_lights[i].position - frag_position;
        float dist2 = dot(d, d);
        vec3 l = d * inversesqrt(dist2);
        vec3 radiance = (point_lights[i].intensity / dist2) * point_lights[i].color;
        vec3 h = normalize(l + v);
        float nl = clamp(dot(n, l), 0.001, 1.0);
        float nv = clamp(abs(dot(n, v)), 0.001, 1.0);
        float nh = clamp(dot(n, h), 0.0, 1.0);
        float x = 1.0 - clamp(dot(v, h), 0.0, 1.0);
        float x2 = x * x;
        vec3 F = f0 + (1.0 - f0) * (x2 * x2 * x);
        float G = nv / (nv * (1.0 - k) + k) * (nl / (nl * (1.0 - k) + k));
        float denom = nh * nh * (a2 - 1.0) + 1.0;
        float D = a2 / (PI * denom * denom);
        color += nl * radiance * ((1.0 - F) * c_diff / PI + F * G * D / (4.0 * nl * nv + 0.001));
    }
    color += base_color.rgb * ambient_light;
    color += material.emissive_factor * material.emissive_factor;  // sic: pyrender squares it
    float alpha = base_color.a;
#ifdef COLOR_0_LOC
    color *= color_multiplier.rgb;
    alpha *= color_multiplier.a;
#endif
#ifdef PROCEDURAL_ALBEDO
    color *= procedural_albedo();  // as vertex colours do (pyrender's color_multiplier)
#endif
    frag_color = clamp(vec4(pow(color, vec3(1.0 / 2.2)), alpha), 0.0, 1.0);
}
