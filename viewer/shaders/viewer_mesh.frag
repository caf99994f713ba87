#version 330 core
// shellfit viewer: Lambert diffuse + Blinn-Phong highlight for directional lights and ambient,
// in linear colour with a 1/2.2 gamma at the end (the same colour calibration as pyrender's
// metallic-roughness shader for a dielectric, at a fraction of its cost on a software rasteriser).
// Back faces are lit with the flipped normal, so open surfaces look right from both sides.
#ifndef MAX_DIRECTIONAL_LIGHTS
#define MAX_DIRECTIONAL_LIGHTS 4
#endif
struct DirectionalLight {
    vec3 direction;
    vec3 color;
    float intensity;
};
struct Material {
    vec4 base_color_factor;
    float roughness_factor;
};
uniform DirectionalLight directional_lights[MAX_DIRECTIONAL_LIGHTS];
uniform int n_directional_lights;
uniform vec3 ambient_light;
uniform vec3 cam_pos;
uniform Material material;

in vec3 frag_position;
in vec3 frag_normal;
in vec4 frag_color;
out vec4 out_color;

const float INV_PI = 0.31830988618;

void main()
{
    vec3 base = material.base_color_factor.rgb * frag_color.rgb;
    vec3 n = normalize(frag_normal);
    if (!gl_FrontFacing) n = -n;
    vec3 v = normalize(cam_pos - frag_position);
    float r = clamp(material.roughness_factor, 0.05, 1.0);
    float shininess = 2.0 / (r * r * r * r) - 2.0;
    float ks = 0.04 * (shininess + 8.0) / 8.0;
    vec3 color = base * ambient_light;
    for (int i = 0; i < n_directional_lights; i++) {
        vec3 l = -normalize(directional_lights[i].direction);
        float nl = max(dot(n, l), 0.0);
        vec3 radiance = directional_lights[i].color * directional_lights[i].intensity;
        vec3 h = normalize(l + v);
        float spec = ks * pow(max(dot(n, h), 0.0), shininess);
        color += radiance * nl * (0.96 * base + spec) * INV_PI;
    }
    out_color = vec4(pow(clamp(color, 0.0, 1.0), vec3(1.0 / 2.2)), 1.0);
}
